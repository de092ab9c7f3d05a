"""Reconstruct one scene, every stage its own Prefect task.

enumerate and segment run once; then each object fans out over seeds through inpaint,
generate, scale and register; select chooses the scene jointly across objects, and the
manifest is committed last. Reruns hit the cache at every stage that did not change.
"""

from __future__ import annotations

import time

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from flows.params import PipelineChoice, resolve_config
from flows.report import thumbnail
from flows.storage import run_storage
from scenecomplete.model import SceneManifest
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.storage import ArtifactStore
from tasks.retry import retry_options
from tasks.scenes import ingest_task
from tasks.stages import PrefectExecutor


@flow(name="reconstruct-scene", flow_run_name="scene-{scene_id}")
def reconstruct_scene_flow(
    dataset_url: str,
    scene_id: str,
    out_url: str,
    layout: str | None = None,
    config: PipelineConfig | PipelineChoice | None = None,
    storage_block: str | None = None,
) -> SceneManifest:
    """Reconstruct ``scene_id`` of the dataset at ``dataset_url`` into the store at ``out_url``.

    ``storage_block`` names an ``S3Storage`` block with the store's credentials (default: the
    environment's, for ``s3://`` stores); secrets are never parameters of a run.

    A scene over its budget (``frame_budget_s``, ``max_objects``) stops starting tasks, commits
    a failed manifest saying why, and fails the run with :class:`BudgetExceeded`.
    """
    started_at = time.time()  # the frame's budget (config.frame_budget_s) counts ingest too
    config = resolve_config(config)
    with run_storage(out_url, storage_block) as store:
        frame_ref = ingest_task.with_options(**retry_options())(dataset_url, layout, scene_id, store, config.ingest)
        manifest = reconstruct_scene(frame_ref, config, store, PrefectExecutor(), started_at=started_at)
        create_markdown_artifact(
            key=_artifact_key(f"scene-{scene_id}"), markdown=scene_summary_markdown(manifest, store),
            description=f"Scene {scene_id}",
        )
    return manifest


def scene_summary_markdown(manifest: SceneManifest, store: ArtifactStore) -> str:
    lines = [
        f"# Scene {manifest.scene_id}: {manifest.status.value}",
        "",
        f"profile `{manifest.profile}`, {len(manifest.objects)} object(s). {manifest.message}",
        "",
        "| object | prompt | hypotheses | best score | position (m) |",
        "|---|---|---|---|---|",
    ]
    for placed in manifest.objects:
        t = placed.pose.translation
        score = placed.hypotheses[0].score if placed.hypotheses else None
        lines.append(
            f"| {placed.object_index} | {placed.prompt.text} | {len(placed.hypotheses)} | "
            f"{'' if score is None else f'{score:.3f}'} | ({t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}) |"
        )
    if "preview" in manifest.files:
        key = manifest.files["preview"].key
        small = thumbnail(store, key)  # embedded: a browser cannot open the store's s3:// URL
        lines += ["", f"![preview of {manifest.scene_id}]({small})" if small else "", f"Preview: {store.uri(key)}"]
    if manifest.timings:
        lines += ["", "| stage | seconds | computed calls |", "|---|---|---|"]
        lines += [f"| {t.stage} | {t.seconds:.2f} | {t.calls} |" for t in manifest.timings]
    return "\n".join(lines)


def _artifact_key(text: str) -> str:
    """Prefect artifact keys allow lowercase letters, digits and dashes only."""
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")[:100] or "scene"
