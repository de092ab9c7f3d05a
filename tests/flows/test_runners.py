"""Scale-out: the dataset flow on a Dask cluster gives what it gives on threads."""

from __future__ import annotations

import pytest
from prefect.task_runners import ThreadPoolTaskRunner

from flows.dataset import reconstruct_dataset
from flows.runners import RunnerSettings, build_task_runner
from scenecomplete.errors import ConfigError
from scenecomplete.storage import ArtifactStore
from tests.flows.backends import config


def test_runner_settings_from_the_environment():
    assert RunnerSettings.from_env({}) == RunnerSettings(kind="threads")
    assert RunnerSettings.from_env({"SCENECOMPLETE_DASK_ADDRESS": "tcp://scheduler:8786"}).kind == "dask"
    assert RunnerSettings.from_env({"SCENECOMPLETE_TASK_RUNNER": "dask", "SCENECOMPLETE_WORKERS": "2"}).workers == 2
    with pytest.raises(ConfigError, match="threads' or 'dask"):
        RunnerSettings.from_env({"SCENECOMPLETE_TASK_RUNNER": "ray"})
    assert isinstance(build_task_runner(), ThreadPoolTaskRunner)


def test_the_dataset_flow_on_a_two_worker_dask_cluster(box_dataset, tmp_path):
    pytest.importorskip("prefect_dask")
    runner = build_task_runner(RunnerSettings(kind="dask", workers=2, processes=False))
    on_dask = reconstruct_dataset.with_options(task_runner=runner)
    summary = on_dask(str(box_dataset), f"file://{tmp_path}/dask", config=config(), max_in_flight=3, return_state=True).result()
    assert (summary.completed, summary.failed) == (3, 0)

    threads = reconstruct_dataset(str(box_dataset), f"file://{tmp_path}/threads", config=config(), return_state=True).result()
    assert threads.completed == 3

    def chosen(url: str, scene: str):
        manifest = ArtifactStore(url).read_manifest(scene)
        return [(o.object_index, o.mesh.sha256, o.pose, [h.mesh.sha256 for h in o.hypotheses]) for o in manifest.objects]

    for scene in ("scene0", "scene1", "scene2"):
        assert chosen(f"file://{tmp_path}/dask", scene) == chosen(f"file://{tmp_path}/threads", scene)
