"""The flows on a real Prefect server: per-stage tasks, the dataset fan-out, failures, reruns."""

from __future__ import annotations

import logging
import uuid

from flows.dataset import _read_manifests, reconstruct_dataset
from flows.scene import reconstruct_scene_flow
from scenecomplete.model import SceneStatus
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import REGISTER_V2, SIMPLE, box_frame


def _config(seeds: int = 2, **replace) -> PipelineConfig:
    return PipelineConfig(profile="custom", seeds=seeds, stages={s: (replace.get(s) or c)() for s, c in SIMPLE.items()})


def _calls(manifest) -> dict[str, int]:
    return {t.stage: t.calls for t in manifest.timings}


def test_scene_flow_runs_every_stage_as_a_task(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    manifest = reconstruct_scene_flow(str(box_dataset), "scene0", out, config=_config())
    assert manifest.status is SceneStatus.COMPLETE and len(manifest.objects) == 2
    store = ArtifactStore(out)
    assert store.read_manifest("scene0") == manifest
    assert all(store.exists(ref.key) for ref in manifest.files.values())
    assert _calls(manifest)["generate"] == 4

    # Same inputs, same backends: every stage is a cache hit.
    again = reconstruct_scene_flow(str(box_dataset), "scene0", out, config=_config())
    assert set(_calls(again).values()) == {0}

    # A new register version recomputes register and select only.
    changed = reconstruct_scene_flow(str(box_dataset), "scene0", out, config=_config(register=REGISTER_V2))
    assert {s: n for s, n in _calls(changed).items() if n} == {"register": 4, "select": 1, "simulate": 1}


def test_dataset_flow_reconstructs_skips_and_records_failures(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    # A scene whose depth is unreadable fails alone; the others go on.
    (box_dataset / "scene1" / "depth.png").write_bytes(b"not a png")
    state = reconstruct_dataset(str(box_dataset), out, config=_config(), max_in_flight=2, return_state=True)
    assert state.is_failed()
    summary = state.result(raise_on_failure=False)
    assert (summary.completed, summary.failed) == (2, 1)
    store = ArtifactStore(out)
    failed = store.read_manifest("scene1")
    assert failed.status is SceneStatus.FAILED and "depth.png" in failed.message
    assert (failed.failure.stage, failed.failure.error) == ("read", "InputError")
    assert store.read_manifest("scene0").status is SceneStatus.COMPLETE

    # Fix the input and rerun: committed scenes are skipped, the failed one is finished.
    import shutil

    from tests.flows.conftest import write_upstream_scene
    from tests.pipeline.simple_backends import box_frame

    shutil.rmtree(box_dataset / "scene1")
    write_upstream_scene(box_dataset, box_frame("scene1", boxes=((0.0, 0.0),)))
    before = {s: store.ref(f"scenes/{s}/manifest.json") for s in ("scene0", "scene2")}
    state = reconstruct_dataset(str(box_dataset), out, config=_config(), return_state=True)
    assert state.is_completed()
    summary = state.result()
    assert (summary.skipped, summary.completed, summary.failed) == (2, 1, 0)
    assert {s: store.ref(f"scenes/{s}/manifest.json") for s in before} == before
    assert store.read_manifest("scene1").status is SceneStatus.COMPLETE


def test_dataset_flow_records_an_internal_error_as_the_cli_does(box_dataset, tmp_path):
    from tests.support.plugins import RaisingGenerateConfig

    out = f"file://{tmp_path}/out"

    def generate():
        return RaisingGenerateConfig(raises="zero_division", scenes=["scene2"], seed=1)

    state = reconstruct_dataset(str(box_dataset), out, config=_config(generate=generate), max_in_flight=2, return_state=True)
    assert state.is_failed()
    summary = state.result(raise_on_failure=False)
    assert (summary.completed, summary.failed) == (2, 1)
    [outcome] = [o for o in summary.outcomes if o.status == "failed"]
    # The same record as `scenecomplete run` writes: the step, across the task boundary, and the traceback.
    failure = ArtifactStore(out).read_manifest("scene2").failure
    assert (failure.stage, failure.seed, failure.error, failure.expected) == ("generate", 1, "ZeroDivisionError", False)
    assert outcome.failure == failure and outcome.record.endswith("/scenes/scene2/manifest.json")
    assert outcome.message.startswith("ZeroDivisionError: division by zero")


def test_an_unreadable_manifest_costs_its_scene_a_rerun_not_the_dataset(caplog):
    store = ArtifactStore(f"memory://manifests-{uuid.uuid4().hex}")
    good = reconstruct_frame(box_frame("scene0"), _config(seeds=1), store)
    reconstruct_frame(box_frame("scene1"), _config(seeds=1), store)
    key = "scenes/scene1/manifest.json"
    store.put_bytes(key, store.get_bytes(key)[:40])  # truncated, as by a full disk

    logger = logging.getLogger("test.read_manifests")
    with caplog.at_level(logging.WARNING, logger=logger.name):
        found = _read_manifests(store, ["scene0", "scene1", "scene2"], logger)

    assert found["scene0"] == good and found["scene1"] is None and found["scene2"] is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "scene scene1" in warnings[0] and "not a readable scene manifest" in warnings[0]
