"""The stage tasks' orchestration: which failures are retried, the gpu tag and its limit."""

from __future__ import annotations

import logging

import pytest
from prefect.client.orchestration import get_client

from flows.dataset import reconstruct_dataset
from flows.scene import reconstruct_scene_flow
from scenecomplete.errors import InputError, StorageError, TransientError
from scenecomplete.model import SceneStatus
from scenecomplete.storage import ArtifactStore
from tasks.retry import RETRY_DELAYS, is_transient, retry_delays
from tasks.stages import gpu_slot, gpu_tag, stage_tags
from tests.flows.backends import (
    CountingGenerateConfig,
    GpuGenerateConfig,
    _Gpu,
    config,
    read_calls,
)
from tests.support.scenes import assert_consistent


@pytest.fixture
def fast_retries(monkeypatch):
    monkeypatch.setenv("SCENECOMPLETE_RETRY_DELAY_SCALE", "0.05")


def test_retry_policy_is_transient_only_and_its_delays_scale():
    assert is_transient(TransientError("x")) and is_transient(StorageError("x")) and is_transient(ConnectionResetError())
    assert not is_transient(InputError("a.png", "bad")) and not is_transient(FileNotFoundError("a"))
    assert retry_delays({}) == list(RETRY_DELAYS) == [1.0, 4.0, 16.0]
    assert retry_delays({"SCENECOMPLETE_RETRY_DELAY_SCALE": "0.1"}) == pytest.approx([0.1, 0.4, 1.6])


def test_a_transient_failure_is_retried_and_the_scene_completes(box_dataset, tmp_path, fast_retries):
    log = tmp_path / "generate.log"
    generate = CountingGenerateConfig(log=str(log), fail="transient_once")
    manifest = reconstruct_scene_flow(
        str(box_dataset), "scene1", f"file://{tmp_path}/out", config=config(seeds=1, generate=generate)
    )
    assert manifest.status is SceneStatus.COMPLETE and len(manifest.objects) == 1
    # One generate step, two calls: the failed one and its retry.
    assert len(read_calls(log)) == 2
    assert {t.stage: t.calls for t in manifest.timings}["generate"] == 1


def test_an_input_error_is_not_retried(box_dataset, tmp_path, fast_retries):
    log = tmp_path / "generate.log"
    generate = CountingGenerateConfig(log=str(log), fail="input")
    state = reconstruct_scene_flow(
        str(box_dataset), "scene1", f"file://{tmp_path}/out", config=config(seeds=1, generate=generate),
        return_state=True,
    )
    assert state.is_failed()
    assert len(read_calls(log)) == 1  # retries=3 would have made it 4


def test_gpu_stages_are_tagged_and_metered_by_the_gpu_limit(box_dataset, tmp_path):
    assert gpu_tag({}) == "gpu" and gpu_tag({"SCENECOMPLETE_GPU_TAG": "gpu-host2"}) == "gpu-host2"
    generate = GpuGenerateConfig(log=str(tmp_path / "generate.log"), sleep=0.05)
    assert stage_tags(generate, {}) == ["gpu"] and stage_tags(CountingGenerateConfig(log="x"), {}) == []

    with get_client(sync_client=True) as client:
        client.create_concurrency_limit(tag="gpu", concurrency_limit=1)  # prefect concurrency-limit create gpu 1
    try:
        _Gpu.peak = 0
        # Scene flow: each stage its own task; the four generate tasks are tagged gpu, nothing else is.
        manifest = reconstruct_scene_flow(str(box_dataset), "scene0", f"file://{tmp_path}/out", config=config(generate=generate))
        assert manifest.status is SceneStatus.COMPLETE
        calls = read_calls(tmp_path / "generate.log.tags")
        assert len(calls) == 4
        assert all(c["tags"] == ["gpu"] and c["task"].startswith("generate-scene0-obj") for c in calls)
        assert _Gpu.peak == 1  # submitted together, run one at a time

        # Dataset flow: a scene is one task; inside it the GPU steps hold the same limit.
        _Gpu.peak = 0
        state = reconstruct_dataset(
            str(box_dataset), f"file://{tmp_path}/out2", config=config(generate=generate), max_in_flight=3,
            return_state=True,
        )
        assert state.result().completed == 3
        assert _Gpu.peak == 1
    finally:
        with get_client(sync_client=True) as client:
            client.delete_concurrency_limit_by_tag("gpu")


def test_a_gpu_slot_without_a_limit_neither_waits_nor_warns(caplog):
    # A CPU-only deployment creates no gpu limit; its GPU steps must not log a warning each.
    with caplog.at_level(logging.DEBUG, logger="prefect"):
        with gpu_slot("gpu-nowhere"):
            pass
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_a_damaged_stored_step_is_recomputed_not_served_from_prefects_cache(box_dataset, tmp_path):
    # Prefect keeps its own copy of each task's result under the step's cache key; serving that
    # copy would skip the artifact store's check, and a damaged mesh would fail every rerun.
    out = tmp_path / "out"
    first = reconstruct_scene_flow(str(box_dataset), "scene1", f"file://{out}", config=config(seeds=1))
    chosen = first.objects[0].hypotheses[0].mesh
    mesh = out / chosen.key
    data = bytearray(mesh.read_bytes())
    data[-5] ^= 0xFF
    mesh.write_bytes(bytes(data))

    second = reconstruct_scene_flow(str(box_dataset), "scene1", f"file://{out}", config=config(seeds=1))
    assert second.status is SceneStatus.COMPLETE
    assert mesh.read_bytes() != bytes(data)  # rewritten by the recomputed step
    calls = {t.stage: t.calls for t in second.timings}
    assert calls["register"] == 1 and calls["generate"] == 0
    assert_consistent(ArtifactStore(f"file://{out}"), "scene1")
