"""One machine, no work pool: serve the deployments from this process (``flow.serve`` quick start).

    prefect server start &                                   # or PREFECT_API_URL of a server
    prefect concurrency-limit create gpu 1                   # GPU profiles: one model at a time
    python -m deployments.serve --dataset /data/frames --out file:///data/results

    prefect deployment run reconstruct-dataset/local                  # the defaults given above
    prefect deployment run reconstruct-dataset/local \\
        --param dataset_url=/data/other --param out_url=s3://bucket/other --param storage_block=results

Four deployments: ``reconstruct-dataset/local``, ``reconstruct-scene/local``,
``evaluate-dataset/local`` and ``reprocess-dataset/local-nightly`` (cron, 02:00 UTC by default:
brings every scene up to date with the backends installed here, recomputing only what a changed
stage invalidates). Runs execute in this process, scenes on its task runner
(``$SCENECOMPLETE_TASK_RUNNER``, see ``flows.runners``). The names differ from ``prefect.yaml``'s
(``on-demand``, ``nightly``), so serving never overwrites the work-pool deployments, nor pauses
their schedules when it stops. Served runs send heartbeats, and the crash automation is made
at start (``deployments.setup``), so a run whose process is killed is marked Crashed.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

from deployments.parameters import DatasetRun, EvaluationRun, ReprocessRun, SceneRun
from flows.dataset import reconstruct_dataset
from flows.evaluate import evaluate_dataset
from flows.params import PipelineChoice
from flows.reprocess import reprocess
from flows.runners import RunnerSettings, build_task_runner
from flows.scene import reconstruct_scene_flow

NIGHTLY = "0 2 * * *"


def build_deployments(
    dataset_url: str,
    out_url: str,
    *,
    profile: str = "classical",
    storage_block: str | None = None,
    cron: str = NIGHTLY,
    runner: RunnerSettings | None = None,
) -> list:
    """The deployments, with these defaults; runs may override every parameter."""
    task_runner = build_task_runner(runner or RunnerSettings.from_env())
    base: dict[str, Any] = {"dataset_url": dataset_url, "out_url": out_url, "config": PipelineChoice(profile=profile), "storage_block": storage_block}
    tags = ["scenecomplete"]
    return [
        reconstruct_dataset.with_options(task_runner=task_runner).to_deployment(
            "local", parameters=DatasetRun(**base).parameters(), tags=tags,
            description="Reconstruct every scene of a dataset that is not up to date.",
        ),
        reconstruct_scene_flow.to_deployment(
            "local", parameters=SceneRun(**base).parameters(), tags=tags,
            description="Reconstruct one scene, every stage its own task (set scene_id).",
        ),
        evaluate_dataset.with_options(task_runner=task_runner).to_deployment(
            "local", parameters=EvaluationRun(**base).parameters(), tags=tags,
            description="Reconstruct and score a dataset with ground truth beside the baselines.",
        ),
        reprocess.with_options(task_runner=task_runner).to_deployment(
            "local-nightly", cron=cron, parameters=ReprocessRun(**base).parameters(), tags=[*tags, "nightly"],
            description="Bring every scene up to date with the installed backends; only what changed recomputes.",
        ),
    ]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True, help="default dataset_url of the deployments")
    parser.add_argument("--out", required=True, help="default out_url (file://, s3://)")
    parser.add_argument("--profile", default="classical", help="default pipeline profile")
    parser.add_argument("--storage-block", default=None, help="S3Storage block name for s3:// stores")
    parser.add_argument("--cron", default=NIGHTLY, help="schedule of the nightly reprocessing (cron, UTC)")
    parser.add_argument("--limit", type=int, default=None, help="flow runs at once in this process")
    args = parser.parse_args(argv)
    from prefect import serve

    from deployments.setup import HEARTBEAT_SECONDS, ensure_crash_automation

    os.environ.setdefault("PREFECT_FLOWS_HEARTBEAT_FREQUENCY", str(HEARTBEAT_SECONDS))  # the runs inherit it
    ensure_crash_automation()

    serve(
        *build_deployments(args.dataset, args.out, profile=args.profile, storage_block=args.storage_block, cron=args.cron),
        limit=args.limit,
    )


if __name__ == "__main__":
    main()
