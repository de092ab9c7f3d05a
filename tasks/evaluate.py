"""Scoring one committed scene against its ground truth (the benchmark, as a task).

The reconstruction is read from the scene's committed manifest — never recomputed here and
never rewritten — and scored with the benchmark's own ``score_scene`` beside the baselines, so a
flow's numbers and ``scenecomplete benchmark``'s are the same numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prefect import task

from scenecomplete.benchmark.baselines import Reconstruction
from scenecomplete.benchmark.run import manifest_reconstructions, score_scene
from scenecomplete.datasets import open_dataset
from scenecomplete.evaluation import MetricsConfig
from scenecomplete.model import SceneManifest, SceneSample, SceneStatus
from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.s3 import s3_options_scope
from tasks.retry import retry_options


class CommittedReconstruction:
    """``score_scene``'s pipeline method (``benchmark.run.PipelineMethod``'s attributes), answered
    from a committed manifest made with ``config``."""

    def __init__(self, store: ArtifactStore, manifest: SceneManifest, config: PipelineConfig) -> None:
        self.store = store
        self.manifest = manifest
        self.config = config
        self.samples = int(getattr(config.stage("select"), "samples", 1))
        self.last_manifest = manifest
        self.last_timings = {t.stage: t.seconds for t in manifest.timings}
        self.last_hypotheses: list = []

    def __call__(self, sample: SceneSample) -> dict[str, Reconstruction]:
        produced, self.last_hypotheses = manifest_reconstructions(self.store, self.manifest, sample.frame.shape)
        return produced


@task(name="score-scene", task_run_name="score-{scene_id}", **retry_options({}))
def score_scene_task(
    dataset_url: str,
    layout: str | None,
    scene_id: str,
    store: ArtifactStore,
    baselines: Sequence[str],
    metrics: MetricsConfig,
    config: PipelineConfig | None = None,
) -> dict[str, Any] | None:
    """The benchmark record of one scene (JSON), or None when the dataset has no ground truth for it.

    ``config`` is the pipeline the scenes were reconstructed with (default: the classical
    profile): its simulate and select settings say how the committed scene is scored.
    Retried on storage errors only; a scene whose ground truth is unusable fails at once.
    """
    with s3_options_scope(store.s3_options):  # an s3:// dataset is read with the store's S3 settings
        sample = open_dataset(dataset_url, layout).read(scene_id)
    if sample.ground_truth is None or not sample.ground_truth.objects:
        return None
    manifest = store.read_manifest(scene_id)
    if manifest is None or manifest.status is SceneStatus.FAILED:
        raise LookupError(f"{store.uri(store.scene_key(scene_id, 'manifest.json'))}: no committed reconstruction")
    pipeline = CommittedReconstruction(store, manifest, config or load_pipeline_config())
    record = score_scene(sample, dataset_url, ["pipeline", *baselines], pipeline, metrics)
    record.pop("_reconstructions", None)
    compute = sum(t.seconds for t in manifest.timings)
    for name in ("pipeline", "pipeline_seed0"):
        if name in record["methods"]:
            record["methods"][name]["method_seconds"] = compute  # the reconstruction's, not this read's
    return record
