"""The flows as work-pool deployments run them: with the task runner this machine is set up for.

``prefect.yaml`` points at these names. A worker imports this file in each flow run's own
process, at the start of the run, so ``$SCENECOMPLETE_TASK_RUNNER`` / ``$SCENECOMPLETE_DASK_ADDRESS``
/ ``$SCENECOMPLETE_WORKERS`` (the worker's environment, or the deployment's ``job_variables.env``)
choose threads or a Dask cluster per deployment (see ``flows.runners``).
"""

from __future__ import annotations

from flows.dataset import reconstruct_dataset as _reconstruct_dataset
from flows.evaluate import evaluate_dataset as _evaluate_dataset
from flows.reprocess import reprocess as _reprocess
from flows.runners import RunnerSettings, build_task_runner
from flows.scene import reconstruct_scene_flow

_runner = build_task_runner(RunnerSettings.from_env())

reconstruct_dataset = _reconstruct_dataset.with_options(task_runner=_runner)
reprocess = _reprocess.with_options(task_runner=_runner)
evaluate_dataset = _evaluate_dataset.with_options(task_runner=_runner)

__all__ = ["evaluate_dataset", "reconstruct_dataset", "reconstruct_scene_flow", "reprocess"]
