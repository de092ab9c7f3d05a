"""Cached step results are checked before use: a damaged entry is recomputed with a warning.

Each case damages one entry of a finished run the way it was seen to happen (a truncated write,
an empty file, a hand-edited pose, a flipped byte in a mesh, a deleted mesh) and reruns: the run
succeeds, only the damaged step is recomputed, its result is the original one, and the warning
names the entry.
"""

from __future__ import annotations

import json
import logging
import uuid

import numpy as np
import pytest

from scenecomplete.errors import StorageError
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, box_frame
from tests.support.scenes import assert_consistent


def _config() -> PipelineConfig:
    return PipelineConfig(profile="custom", seeds=2, stages={stage: config() for stage, config in SIMPLE.items()})


def _calls(manifest) -> dict[str, int]:
    return {timing.stage: timing.calls for timing in manifest.timings}


def _entry(store: ArtifactStore, stage: str, object_index: int, seed: int) -> str:
    """The folder of one object's and seed's stored result of a stage."""
    for key in store.list(f"artifacts/{stage}"):
        if key.endswith("/result.json"):
            stored = json.loads(store.get_bytes(key))
            if stored["object_index"] == object_index and stored["seed"] == seed:
                return key.rsplit("/", 1)[0]
    raise AssertionError(f"no {stage} result for object {object_index} seed {seed}")


def _truncate(store, folder):
    data = store.get_bytes(f"{folder}/result.json")
    store.put_bytes(f"{folder}/result.json", data[: len(data) // 2])


def _empty(store, folder):
    store.put_bytes(f"{folder}/result.json", b"")


def _move_one_metre(store, folder):
    stored = json.loads(store.get_bytes(f"{folder}/result.json"))
    stored["pose"]["matrix"][0][3] += 1.0
    store.put_bytes(f"{folder}/result.json", json.dumps(stored).encode())


def _drop_checksum(store, folder):  # as written before results carried one
    stored = json.loads(store.get_bytes(f"{folder}/result.json"))
    del stored["checksum"]
    store.put_bytes(f"{folder}/result.json", json.dumps(stored).encode())


def _flip_a_mesh_byte(store, folder):
    data = bytearray(store.get_bytes(f"{folder}/mesh.ply"))
    data[-5] ^= 0xFF
    store.put_bytes(f"{folder}/mesh.ply", bytes(data))


def _delete_mesh(store, folder):
    store.delete(f"{folder}/mesh.ply")


def _delete_result(store, folder):
    store.delete(f"{folder}/result.json")


CASES = {
    "truncated result": ("register", _truncate, "is not a readable RegisterResult"),
    "empty result": ("register", _empty, "is not a readable RegisterResult"),
    "hand-edited pose": ("register", _move_one_metre, "does not match its checksum"),
    "result without checksum": ("register", _drop_checksum, "has no checksum"),
    "corrupted register mesh": ("register", _flip_a_mesh_byte, "names an artifact that is gone or changed"),
    "deleted generate mesh": ("generate", _delete_mesh, "names an artifact that is gone or changed"),
    "deleted result": ("register", _delete_result, None),  # indistinguishable from never computed
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_cache_entry_is_recomputed(case, caplog):
    stage, damage, warning = CASES[case]
    store = ArtifactStore(f"memory://cache-{uuid.uuid4().hex}")
    first = reconstruct_frame(box_frame(), _config(), store)
    chosen = first.objects[0]
    folder = _entry(store, stage, chosen.object_index, chosen.hypotheses[0].provenance.seed)
    damage(store, folder)

    with caplog.at_level(logging.WARNING, logger="scenecomplete.pipeline.steps"):
        second = reconstruct_frame(box_frame(), _config(), store)

    expected = {name: 0 for name in _calls(first)} | {stage: 1}
    assert _calls(second) == expected
    np.testing.assert_allclose(second.objects[0].pose.as_matrix(), chosen.pose.as_matrix(), atol=1e-12)
    assert_consistent(store, first.scene_id)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "recomputing" in r.getMessage()]
    if warning is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warning in warnings[0] and folder in warnings[0]
    third = reconstruct_frame(box_frame(), _config(), store)
    assert set(_calls(third).values()) == {0}  # the recomputed entry is sound again


def test_a_storage_outage_while_checking_is_raised_not_recomputed(monkeypatch):
    store = ArtifactStore(f"memory://cache-{uuid.uuid4().hex}")
    reconstruct_frame(box_frame(), _config(), store)
    real = ArtifactStore.get_bytes

    def outage(self, key_or_ref):
        key = getattr(key_or_ref, "key", key_or_ref)
        if key.startswith("artifacts/register/"):
            raise StorageError("cannot read: connection refused")
        return real(self, key_or_ref)

    monkeypatch.setattr(ArtifactStore, "get_bytes", outage)
    with pytest.raises(StorageError, match="connection refused"):  # a retry, not a recompute, is the cure
        reconstruct_frame(box_frame(), _config(), store)


def test_a_damaged_result_does_not_count_as_stored():
    # The GPU executor skips the GPU slot for stored results; a damaged one is computed on the GPU.
    store = ArtifactStore(f"memory://cache-{uuid.uuid4().hex}")
    manifest = reconstruct_frame(box_frame(), _config(), store)
    config = _config().stage("enumerate")
    assert steps.is_stored(store, config, manifest.frame)
    store.put_bytes(steps.result_key(config, manifest.frame), b"")
    assert not steps.is_stored(store, config, manifest.frame)
