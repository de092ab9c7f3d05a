"""Bring a dataset's results up to date after a stage's backend, version or parameters changed.

Give the new pipeline (a resolved config, or a profile with overrides — the nightly deployment
passes the profile, so a worker whose packages were upgraded picks the new versions up). Every
scene whose committed manifest was made by other backends is reconstructed; because each step's
artifact key is derived from its inputs and its backend, only the changed stage and the stages
downstream of it compute — everything upstream is read back from the store. Scenes already up
to date are not touched.

The report counts, per stage, the step calls computed against those the scenes need (from the
manifests' timings), so "a new select backend recomputed 10 of 1,200 step calls" is a number
in the UI, not a guess.
"""

from __future__ import annotations

from collections import Counter

from prefect import flow
from prefect.artifacts import create_markdown_artifact
from prefect.states import State
from prefect.task_runners import ThreadPoolTaskRunner

from flows.dataset import DatasetSummary, run_dataset, summary_state
from flows.params import PipelineChoice, resolve_config
from flows.report import publish
from flows.runs import reprocess_run_name
from flows.storage import run_storage
from scenecomplete.pipeline.config import PipelineConfig


@flow(name="reprocess-dataset", flow_run_name=reprocess_run_name, task_runner=ThreadPoolTaskRunner(max_workers=4))
def reprocess(
    dataset_url: str,
    out_url: str,
    config: PipelineConfig | PipelineChoice | None = None,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    max_in_flight: int = 8,
    storage_block: str | None = None,
    shard: str | None = None,
) -> State:
    """Recompute, across the dataset at ``dataset_url``, what depends on what changed in ``config``.

    Returns the dataset flow's state: Completed (or Failed if a scene failed) with the
    :class:`~flows.dataset.DatasetSummary` as data, whose ``stages`` say what was recomputed.
    """
    with run_storage(out_url, storage_block) as store:
        summary = run_dataset(
            dataset_url, store, resolve_config(config), layout=layout, scene_ids=scene_ids,
            max_in_flight=max_in_flight, shard=shard, kind="reprocess",
        )
        report = reprocess_markdown(summary)
        create_markdown_artifact(key="reprocess-report", markdown=report, description="What changed and what it cost")
        publish(summary, store, "reprocess")
    # The report's first line is the state's message, which Prefect logs once as the run ends.
    return summary_state(summary, report.splitlines()[0])


def reprocess_markdown(summary: DatasetSummary) -> str:
    changed = Counter(stage for outcome in summary.outcomes for stage in outcome.changed)
    new = sum(1 for o in summary.outcomes if o.status != "skipped" and not o.changed)
    computed = sum(c.computed for c in summary.stages.values())
    needed = sum(c.total for c in summary.stages.values())
    ran = [stage for stage, count in summary.stages.items() if count.computed]
    lines = [
        (
            f"Reprocessed {summary.total - summary.skipped} of {summary.total} scenes "
            f"({summary.completed} complete, {summary.empty} empty, {summary.failed} failed): "
            f"{computed} of {needed} step calls computed ({100 * summary.computed_fraction:.1f}%), "
            f"{needed - computed} reused; stages that ran: {', '.join(ran) if ran else 'none'}."
        ),
        "",
        "| stage | scenes where it changed | computed | needed | compute seconds |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {stage} | {changed.get(stage, 0)} | {count.computed} | {count.total} | {count.seconds:.2f} |"
        for stage, count in summary.stages.items()
    ]
    if new:
        lines += ["", f"{new} scene(s) had no committed result (new, or failed before) and were reconstructed in full."]
    if summary.failed:
        lines += ["", f"{summary.failed} scene(s) failed; see the reprocess-stages artifact."]
    return "\n".join(lines)
