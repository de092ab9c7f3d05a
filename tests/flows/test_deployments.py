"""Deployment definitions: the served ones and prefect.yaml's, parameters valid against the flows."""

from __future__ import annotations

import importlib
from pathlib import Path

import prefect
import pytest
import yaml
from prefect.client.orchestration import get_client
from prefect.utilities.schema_tools import validate

from deployments.parameters import DatasetRun
from deployments.serve import build_deployments
from flows.params import PipelineChoice

REPO = Path(__file__).resolve().parents[2]


def _errors(deployment) -> list:
    return validate(deployment.parameters, deployment._parameter_openapi_schema.model_dump(), ignore_required=True)


def test_served_deployments_validate_and_the_server_accepts_their_runs(tmp_path):
    deployments = build_deployments("/data/frames", f"file://{tmp_path}/out", profile="classical")
    assert [(d.flow_name, d.name) for d in deployments] == [
        ("reconstruct-dataset", "local"),
        ("reconstruct-scene", "local"),
        ("evaluate-dataset", "local"),
        ("reprocess-dataset", "local-nightly"),
    ]
    assert all(_errors(d) == [] for d in deployments)
    nightly = deployments[-1]
    assert [s.schedule.cron for s in nightly.schedules] == ["0 2 * * *"]
    assert nightly.parameters["config"] == {"profile": "classical", "overrides": {}}

    # Registered on the server, a run with a pipeline by profile and overrides passes its schema.
    deployment_id = deployments[0].apply()
    with get_client(sync_client=True) as client:
        run = client.create_flow_run_from_deployment(
            deployment_id,
            parameters=DatasetRun(
                dataset_url="/data/other", out_url="s3://bucket/run", storage_block="results",
                config=PipelineChoice(profile="classical", seeds=2, overrides={"select.backend": "classical"}),
            ).parameters(),
        )
        assert run.parameters["config"]["seeds"] == 2
        client.delete_flow_run(run.id)
        with pytest.raises(Exception, match="(?i)validation"):  # the server does check
            client.create_flow_run_from_deployment(deployment_id, parameters={"config": {"profile": 3, "stages": 1}})
        client.delete_deployment(deployment_id)


def test_prefect_yaml_entrypoints_exist_and_their_parameters_validate():
    document = yaml.safe_load((REPO / "prefect.yaml").read_text())
    # Pinned to what the lock file installs, so `prefect deploy` warns of no mismatch.
    pinned = next(line for line in (REPO / "constraints.txt").read_text().splitlines() if line.startswith("prefect=="))
    assert document["prefect-version"] == pinned.split("==")[1] == prefect.__version__
    names = set()
    for deployment in document["deployments"]:
        path, _, attribute = deployment["entrypoint"].partition(":")
        module = importlib.import_module(path.removesuffix(".py").replace("/", "."))
        flow = getattr(module, attribute)
        flow.validate_parameters(deployment["parameters"])  # raises on a wrong name or type
        names.add((flow.name, deployment["name"]))
    assert ("reprocess-dataset", "nightly") in names and ("reconstruct-dataset", "on-demand") in names
    nightly = next(d for d in document["deployments"] if d["name"] == "nightly")
    assert nightly["schedules"][0]["cron"] == "0 2 * * *" and nightly["schedules"][0]["active"] is True
    # Served deployments have names of their own: serving never overwrites (or pauses) these.
    served = {(d.flow_name, d.name) for d in build_deployments("/data", "file:///out")}
    assert not served & names
    # The defaults run as written: the classical profile on the dataset the build step writes.
    from deployments.setup import DEMO_DATASET

    assert {d["parameters"]["dataset_url"] for d in document["deployments"]} == {str(DEMO_DATASET)}
    assert {d["parameters"]["config"]["profile"] for d in document["deployments"]} == {"classical"}
    assert all(d["work_pool"]["job_variables"]["env"]["PREFECT_FLOWS_HEARTBEAT_FREQUENCY"] == "30" for d in document["deployments"])
    assert "deployments.setup" in document["build"][0]["prefect.deployments.steps.run_shell_script"]["script"]


def test_the_crash_automation_is_prefects_zombie_recipe_and_replaces_its_namesake():
    from prefect.automations import Automation

    from deployments.setup import AUTOMATION_NAME, ensure_crash_automation

    first = ensure_crash_automation()
    second = ensure_crash_automation()
    saved = Automation.read(name=AUTOMATION_NAME)
    assert str(saved.id) == second != first  # one automation of that name, the newest rule
    trigger = saved.trigger
    assert trigger.posture == "Proactive" and trigger.after == {"prefect.flow-run.heartbeat"}
    assert "prefect.flow-run.heartbeat" in trigger.expect and trigger.within.total_seconds() == 90
    assert saved.actions[0].type == "change-flow-run-state" and saved.actions[0].state.value == "CRASHED"
    saved.delete()
