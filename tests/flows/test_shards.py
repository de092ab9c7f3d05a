"""A dataset split over several runs: shards, the check tasks, the run's name and what it resumes."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

from flows.dataset import reconstruct_dataset
from flows.runs import NAME_PART, run_name
from scenecomplete.errors import ConfigError
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.dataset import Shard
from scenecomplete.storage import ArtifactStore
from tests.flows.conftest import write_upstream_scene
from tests.pipeline.simple_backends import SIMPLE, box_frame

SCENES = [f"scene{i:02d}" for i in range(8)]


def _config() -> PipelineConfig:
    return PipelineConfig(profile="custom", seeds=1, stages={s: c() for s, c in SIMPLE.items()})


def test_shards_split_a_dataset_with_every_scene_in_exactly_one():
    parts = [Shard.parse(f"{i}/3") for i in range(3)]
    ids = [f"s{i}" for i in range(300)]
    chosen = [part.select(ids) for part in parts]
    assert sorted(sum(chosen, [])) == sorted(ids) and all(len(c) > 60 for c in chosen)
    assert Shard.parse(None).select(ids) == ids and str(Shard.parse(" 2 / 3 ")) == "2/3"
    for bad in ("3/3", "1", "a/b", "-1/2", "0/0"):
        with pytest.raises(ConfigError, match="shard"):
            Shard.parse(bad)


def test_two_workers_on_one_sharded_dataset_compute_every_scene_exactly_once(tmp_path):
    root = tmp_path / "dataset"
    for index, scene_id in enumerate(SCENES):
        write_upstream_scene(root, box_frame(scene_id, boxes=((-0.1 + 0.02 * index, 0.0),)))
    out = f"file://{tmp_path}/out"

    def worker(shard: str):
        return reconstruct_dataset(str(root), out, config=_config(), shard=shard, max_in_flight=2, return_state=True)

    with ThreadPoolExecutor(max_workers=2) as pool:  # both at once, on one output
        states = list(pool.map(worker, ["0/2", "1/2"]))
    summaries = [state.result() for state in states]
    done = [[o.scene_id for o in s.outcomes if o.status == "complete"] for s in summaries]
    assert sorted(done[0] + done[1]) == SCENES and not set(done[0]) & set(done[1])
    assert all(s.skipped == 0 and s.failed == 0 for s in summaries)
    # Every scene's stages were computed by the one run that owned it.
    assert all(o.stages["segment"].computed == 1 for s in summaries for o in s.outcomes)
    store = ArtifactStore(out)
    assert all(store.read_manifest(s) is not None for s in SCENES)

    # The whole dataset afterwards: everything is up to date, decided by the check tasks.
    again = reconstruct_dataset(str(root), out, config=_config(), return_state=True).result()
    assert (again.skipped, again.completed) == (len(SCENES), 0)
    assert sum(c.total for c in again.stages.values()) == sum(c.total for s in summaries for c in s.stages.values())

    with get_client(sync_client=True) as client:
        names = [client.read_flow_run(state.state_details.flow_run_id).name for state in states]
        progress = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["dataset-progress"])))
    assert names == [run_name("dataset", {"dataset_url": str(root), "out_url": out, "shard": f"{i}/2"}) for i in (0, 1)]
    assert names[0].endswith("/dataset → …" + out[-(NAME_PART - 1) :] + " shard 0/2")
    assert progress and all(a.type == "progress" for a in progress)


def test_a_rerun_after_a_failed_run_names_the_run_it_resumes(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    (box_dataset / "scene1" / "depth.png").write_bytes(b"not a png")
    failed = reconstruct_dataset(str(box_dataset), out, config=_config(), return_state=True)
    assert failed.is_failed()
    with get_client(sync_client=True) as client:
        failed_name = client.read_flow_run(failed.state_details.flow_run_id).name
    rerun = reconstruct_dataset(str(box_dataset), out, config=_config(), return_state=True).result(raise_on_failure=False)
    assert rerun.resumes.startswith(f"{failed_name} ({failed.state_details.flow_run_id}), which ended Failed")
    assert rerun.skipped == 2  # what the failed run committed is up to date here
