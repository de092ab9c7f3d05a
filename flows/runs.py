"""Names of dataset runs, and which earlier run a rerun resumes.

A run is named by what it does: ``dataset graspnet → s3://results/main`` (with ``shard 1/4``
when it is one part), so the runs list tells datasets and outputs apart. A run that finds an
earlier run of the same flow, dataset, output and shard that ended Crashed, Failed or Cancelled
says that it resumes it (in its log and its summary): the scenes that run committed are up to
date here, the rest are computed.
"""

from __future__ import annotations

from typing import Any

from scenecomplete.pipeline.dataset import Shard

NAME_PART = 40


def short_url(url: str, limit: int = NAME_PART) -> str:
    """The end of a URL, readable in a list of runs (``…/datasets/graspnet``)."""
    text = str(url).rstrip("/")
    return text if len(text) <= limit else "…" + text[-(limit - 1) :]


def run_name(kind: str, parameters: dict[str, Any]) -> str:
    name = f"{kind} {short_url(parameters.get('dataset_url', '?'))} → {short_url(parameters.get('out_url', '?'))}"
    shard = parameters.get("shard")
    if shard and Shard.parse(shard).count > 1:
        name += f" shard {Shard.parse(shard)}"
    return name


def _current_parameters() -> dict[str, Any]:
    from prefect.runtime import flow_run

    return dict(flow_run.parameters)


def dataset_run_name() -> str:
    return run_name("dataset", _current_parameters())


def reprocess_run_name() -> str:
    return run_name("reprocess", _current_parameters())


def evaluate_run_name() -> str:
    return run_name("evaluate", _current_parameters())


RESUMED_STATES = ("CRASHED", "FAILED", "CANCELLED")
SAME_RUN = ("dataset_url", "out_url", "shard", "scene_ids")


def resumed_run() -> str:
    """``"<name> (<id>), which ended Crashed at <time>"`` for the newest earlier run of this flow with
    the same dataset, output and shard that did not complete; '' when there is none (or no server)."""
    from prefect import get_client
    from prefect.client.schemas.filters import (
        FlowFilter,
        FlowFilterName,
        FlowRunFilter,
        FlowRunFilterId,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.client.schemas.sorting import FlowRunSort
    from prefect.context import FlowRunContext

    context = FlowRunContext.get()
    if context is None or context.flow_run is None:
        return ""
    me = context.flow_run
    wanted = {key: me.parameters.get(key) for key in SAME_RUN}
    with get_client(sync_client=True) as client:
        flow = client.read_flow(me.flow_id)
        runs = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(
                id=FlowRunFilterId(not_any_=[me.id]),
                state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType[s] for s in RESUMED_STATES])),
            ),
            flow_filter=FlowFilter(name=FlowFilterName(any_=[flow.name])),
            sort=FlowRunSort.START_TIME_DESC,
            limit=50,
        )
    for run in runs:
        if {key: run.parameters.get(key) for key in SAME_RUN} == wanted:
            ended = run.end_time or (run.state.timestamp if run.state else None)
            when = f" at {ended:%Y-%m-%d %H:%M:%S} UTC" if ended else ""
            state = run.state.name if run.state else "?"
            return f"{run.name} ({run.id}), which ended {state}{when}"
    return ""
