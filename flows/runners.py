"""Where a dataset flow's scene tasks run: threads here, or a Dask cluster.

``build_task_runner(RunnerSettings(...))`` makes the runner; pass it with
``reconstruct_dataset.with_options(task_runner=...)``. Task runners are flow *options*, not
parameters (they are not data a run is asked to process), so a deployment picks one when it is
built: ``deployments/`` reads :meth:`RunnerSettings.from_env` at that moment.

* ``threads`` (default): a thread pool in the flow's process. Scene tasks spend most of their
  time in NumPy, Open3D and embree, which release the GIL, and in storage I/O; threads share the
  process's loaded models (a GPU model loads once per process, see ``steps.backend``).
* ``dask``: a ``prefect_dask.DaskTaskRunner``, on a temporary ``LocalCluster`` (``workers``
  processes or, with ``processes=False``, threads) or on an existing cluster's scheduler at
  ``address`` (``tcp://scheduler:8786``): each Dask worker is a process with its own models, so
  a machine runs one worker per GPU.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Literal

from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner
from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.errors import ConfigError

RUNNER_VARIABLE = "SCENECOMPLETE_TASK_RUNNER"
ADDRESS_VARIABLE = "SCENECOMPLETE_DASK_ADDRESS"
WORKERS_VARIABLE = "SCENECOMPLETE_WORKERS"


class RunnerSettings(BaseModel):
    """How scene tasks are executed."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["threads", "dask"] = Field(default="threads", description="Thread pool here, or a Dask cluster.")
    workers: int | None = Field(
        default=None, ge=1, description="Threads, or LocalCluster workers (default: threads 4, Dask one per core)."
    )
    address: str | None = Field(default=None, description="Scheduler of an existing Dask cluster (kind=dask).")
    processes: bool = Field(default=True, description="LocalCluster workers are processes (False: threads).")
    threads_per_worker: int = Field(default=1, ge=1, description="Threads in each LocalCluster worker.")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> RunnerSettings:
        """``$SCENECOMPLETE_TASK_RUNNER`` (threads|dask), ``$SCENECOMPLETE_DASK_ADDRESS``, ``$SCENECOMPLETE_WORKERS``.

        An address alone implies ``dask``.
        """
        env = os.environ if environ is None else environ
        address = (env.get(ADDRESS_VARIABLE) or "").strip() or None
        kind = (env.get(RUNNER_VARIABLE) or "").strip().lower() or ("dask" if address else "threads")
        if kind not in ("threads", "dask"):
            raise ConfigError(f"{RUNNER_VARIABLE} must be 'threads' or 'dask', got {kind!r}")
        workers_text = (env.get(WORKERS_VARIABLE) or "").strip()
        try:
            workers = int(workers_text) if workers_text else None
        except ValueError:
            raise ConfigError(f"{WORKERS_VARIABLE} must be a whole number, got {workers_text!r}") from None
        return cls.model_validate({"kind": kind, "workers": workers, "address": address})  # kind is checked above


def build_task_runner(settings: RunnerSettings | None = None) -> TaskRunner:
    """The task runner the settings describe (threads by default)."""
    settings = settings or RunnerSettings()
    if settings.kind == "threads":
        return ThreadPoolTaskRunner(max_workers=settings.workers or 4)
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError as error:
        raise ConfigError("the dask task runner needs prefect-dask: pip install 'scenecomplete[dask]'") from error
    if settings.address:
        if settings.workers is not None:
            raise ConfigError("an existing Dask cluster has its own workers: give an address or a worker count, not both")
        return DaskTaskRunner(address=settings.address)
    cluster_kwargs = {
        "n_workers": settings.workers or os.cpu_count() or 1,
        "threads_per_worker": settings.threads_per_worker,
        "processes": settings.processes,
        "dashboard_address": None,  # no web server to bind on a shared machine
    }
    return DaskTaskRunner(cluster_class="distributed.LocalCluster", cluster_kwargs=cluster_kwargs)
