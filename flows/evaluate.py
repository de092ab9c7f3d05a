"""The benchmark as a flow: reconstruct a dataset that has ground truth, then score every scene.

Reconstruction is the dataset flow's own work (scenes already committed with these backends are
read, not recomputed); ``reconstruct=False`` scores only what is committed. Each scene is then
scored in a task of its own with the benchmark's ``score_scene`` (MIoU, CD, EMD, MMD-EMD, GC),
beside the baselines — PartialDecomp and HullExtrude by default, the references the method
must beat. The dataset table carries the metrics per scene; a second artifact holds the means
per method, and the store gets every scene's record under ``runs/``.
"""

from __future__ import annotations

import math
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect.states import Completed, Failed, State
from prefect.task_runners import ThreadPoolTaskRunner

from flows.dataset import (
    DatasetSummary,
    SceneOutcome,
    _read_manifests,
    bounded,
    committed_outcome,
    run_dataset,
)
from flows.params import PipelineChoice, resolve_config
from flows.report import publish
from flows.runs import evaluate_run_name
from flows.storage import run_storage
from scenecomplete.benchmark.baselines import LABELS
from scenecomplete.benchmark.run import aggregate
from scenecomplete.datasets import open_dataset
from scenecomplete.evaluation import MetricsConfig
from scenecomplete.model import SceneFailure
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.dataset import run_scenes
from scenecomplete.storage import ArtifactStore
from tasks.evaluate import score_scene_task
from tasks.retry import retry_options

SCORED = ("complete", "empty", "skipped", "committed")


@flow(name="evaluate-dataset", flow_run_name=evaluate_run_name, task_runner=ThreadPoolTaskRunner(max_workers=4))
def evaluate_dataset(
    dataset_url: str,
    out_url: str,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    config: PipelineConfig | PipelineChoice | None = None,
    reconstruct: bool = True,
    baselines: list[str] = ["partial", "hull_extrude"],  # noqa: B006 - Prefect parameters are copied per run
    metrics: MetricsConfig | None = None,
    max_in_flight: int = 8,
    storage_block: str | None = None,
) -> State:
    """Reconstruct (unless ``reconstruct=False``) and score the scenes of ``dataset_url``.

    Args:
        baselines: benchmark baselines scored beside the pipeline (``scenecomplete.benchmark.baselines``).
        metrics: sample counts and switches of the metrics (default: the paper's, ~2-4 s a scene).

    Returns:
        Completed with ``{"summary": DatasetSummary, "methods": means per method, "scenes": records}``;
        Failed (with the same data) when a scene could not be reconstructed or scored.
    """
    with run_storage(out_url, storage_block) as store:
        return _evaluate(
            dataset_url, store, layout, scene_ids, resolve_config(config), reconstruct, list(baselines),
            metrics or MetricsConfig(), max_in_flight,
        )


def _evaluate(
    dataset_url: str, store: ArtifactStore, layout: str | None, scene_ids: list[str] | None, config: PipelineConfig,
    reconstruct: bool, baselines: list[str], metrics: MetricsConfig, max_in_flight: int,
) -> State:
    logger = get_run_logger()
    if reconstruct:
        summary = run_dataset(
            dataset_url, store, config, layout=layout, scene_ids=scene_ids, max_in_flight=max_in_flight, kind="evaluation"
        )
    else:
        summary = committed_summary(dataset_url, store, layout, scene_ids)

    raw: dict[str, dict[str, Any]] = {}
    records: dict[str, dict[str, Any]] = {}
    problems: dict[str, str] = {}
    scorable = [o.scene_id for o in summary.outcomes if o.status in SCORED]
    score = score_scene_task.with_options(**retry_options())

    def submit(s: str) -> Any:
        return score.submit(dataset_url, layout, s, store, list(baselines), metrics, config)

    def unscored(scene_id: str, failure: SceneFailure) -> str:
        # The scene's reconstruction stands (it is committed); only its scores are missing.
        problems[scene_id] = f"{failure.error}: {failure.message}"
        logger.error("scoring %s failed: %s", scene_id, problems[scene_id])
        return ""

    finished = ((scene_id, future.result) for scene_id, future, _ in bounded(scorable, max_in_flight, submit))
    for result in run_scenes(finished, unscored, scene_ids=scorable).results:
        if result.failure is not None:
            continue
        if result.value is None:
            problems[result.scene_id] = "no ground truth"
        else:
            raw[result.scene_id], records[result.scene_id] = result.value, finite(result.value)

    methods = ["pipeline", *baselines]
    ordered = [raw[o.scene_id] for o in summary.outcomes if o.scene_id in raw]  # NaN-aware means
    means = finite(aggregate(ordered, methods)) if ordered else {"methods": {}}
    columns = {o.scene_id: _metric_columns(records.get(o.scene_id), baselines, problems.get(o.scene_id, "")) for o in summary.outcomes}
    create_markdown_artifact(
        key="evaluation-metrics", markdown=metrics_markdown(means, len(ordered)), description=f"{dataset_url}: means per method"
    )
    url = publish(
        summary, store, "evaluation", metrics=columns,
        document={"evaluation": means, "scenes": [records[o.scene_id] for o in summary.outcomes if o.scene_id in records], "unscored": problems},
    )
    data = {"summary": summary, "methods": means.get("methods", {}), "scenes": records, "unscored": problems, "report": url}
    message = f"{len(records)} of {summary.total} scenes scored; {summary.message()}"
    failed_scoring = {s: p for s, p in problems.items() if p != "no ground truth"}
    if summary.failed or failed_scoring:
        return Failed(message=message, data=data)
    return Completed(message=message, data=data)


def committed_summary(
    dataset_url: str, store: ArtifactStore, layout: str | None, scene_ids: list[str] | None
) -> DatasetSummary:
    """The committed state of the dataset's scenes, computing nothing (``reconstruct=False``)."""
    wanted = list(scene_ids) if scene_ids is not None else open_dataset(dataset_url, layout).scene_ids()
    manifests = _read_manifests(store, wanted, get_run_logger())

    def outcome(scene_id: str) -> SceneOutcome:
        manifest = manifests.get(scene_id)
        if manifest is None:
            return SceneOutcome(scene_id=scene_id, status="missing", message="not reconstructed")
        return committed_outcome(store, manifest, "committed" if manifest.status.value != "failed" else "failed")

    outcomes = [outcome(s) for s in wanted]
    return DatasetSummary(
        dataset_url=dataset_url, out_url=store.url, total=len(outcomes), completed=0, empty=0,
        skipped=sum(o.status == "committed" for o in outcomes), failed=sum(o.status == "failed" for o in outcomes),
        seconds=0.0, outcomes=outcomes,
    )


def _metric_columns(record: dict[str, Any] | None, baselines: list[str], problem: str) -> dict[str, Any]:
    """Per-scene table columns: the pipeline's MIoU, CD (x1e4), GC (%), and each baseline's MIoU."""
    methods = (record or {}).get("methods", {})
    pipeline = methods.get("pipeline", {})
    columns: dict[str, Any] = {
        "miou": _round(pipeline.get("miou")),
        "cd_x1e4": _round(pipeline.get("cd"), 1e4),
        "gc_pct": _round(pipeline.get("gc")),
    }
    columns.update({f"miou_{b}": _round(methods.get(b, {}).get("miou")) for b in baselines})
    columns["scored"] = "yes" if record is not None else (problem or "no")
    return columns


def metrics_markdown(means: dict[str, Any], scenes: int) -> str:
    lines = [
        f"# Means over {scenes} scored scene(s)",
        "",
        "| method | MIoU ↑ | CD x1e4 ↓ | EMD x1e2 ↓ | MMD-EMD x1e2 ↓ | GC % ↓ | objects |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, row in means.get("methods", {}).items():
        label = LABELS.get(method.removesuffix("_seed0"), method) + (" (seed 0)" if method.endswith("_seed0") else "")
        lines.append(
            f"| {label} | {_fmt(row.get('miou'))} | {_fmt(row.get('cd'), 1e4)} | {_fmt(row.get('emd'), 1e2)} | "
            f"{_fmt(row.get('mmd_emd'), 1e2)} | {_fmt(row.get('gc'))} | {row.get('objects', '')} |"
        )
    return "\n".join(lines)


def finite(value: Any) -> Any:
    """A JSON document with NaN and infinities as None (JSON has no NaN; the store refuses it)."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _round(value: Any, scale: float = 1.0) -> float | None:
    return None if value is None else round(float(value) * scale, 4)


def _fmt(value: Any, scale: float = 1.0) -> str:
    return "–" if value is None else f"{float(value) * scale:.3f}"
