"""A scene commit under faults: killed at every write, a full disk, twenty writers at once.

The bar: after any of these and a rerun, the manifest's hashes match its files, and no file of
another run (a stale object mesh, a half-written version) is reachable from it.
"""

from __future__ import annotations

import errno
import os
import shutil
import threading
import uuid
from pathlib import Path

import fsspec
import pytest
from fsspec.implementations.memory import MemoryFileSystem

from scenecomplete.errors import StorageError
from scenecomplete.model import Pose
from scenecomplete.pipeline import export
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import REGISTER_V2, SIMPLE, box_frame
from tests.support.scenes import assert_consistent, killed_write, partial_files, stray_files

THREE_BOXES = ((-0.15, 0.0), (0.0, 0.02), (0.15, -0.02))
ONE_BOX = ((0.05, 0.0),)
COMMIT_WRITES = 14
"""A one-object commit's writes: mesh, poses, glb, preview, the simulator's nine files (scene.xml,
table and object URDFs, visual and collision meshes, scene.json, settle.json, and the physically
refined refined.xml and refined.json), the manifest."""


def _config(**replace) -> PipelineConfig:
    stages = {stage: (replace.get(stage) or config)() for stage, config in SIMPLE.items()}
    return PipelineConfig(profile="custom", seeds=2, stages=stages)


def _old_run(store: ArtifactStore):
    return reconstruct_frame(box_frame(boxes=THREE_BOXES), _config(), store)


def _new_run(store: ArtifactStore):
    """A rerun with a changed parameter and fewer objects: every file of the old commit is stale."""
    return reconstruct_frame(box_frame(boxes=ONE_BOX), _config(register=REGISTER_V2), store)


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A local store holding both runs' steps, with the old run committed: copies of it make each
    kill point's rerun do only the commit."""
    root = tmp_path_factory.mktemp("template") / "store"
    store = ArtifactStore(f"file://{root}")
    _new_run(store)
    _old_run(store)
    return root


class _Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so no handler that catches those runs."""


def _scene_writes(store_type, monkeypatch, *, fail_at: int | None, kill: bool) -> list[str]:
    """Counts the writes into scenes/; the ``fail_at``-th (from 0) raises instead of writing."""
    seen: list[str] = []
    real = store_type.put_bytes

    def put_bytes(self, key, data, media_type=None):
        if key.startswith("scenes/"):
            seen.append(key)
            if fail_at is not None and len(seen) - 1 == fail_at:
                if kill:
                    raise _Killed(key)
                raise StorageError(f"injected failure writing {key}")
        return real(self, key, data, media_type)

    monkeypatch.setattr(store_type, "put_bytes", put_bytes)
    if kill:  # a killed process cleans nothing up
        monkeypatch.setattr(store_type, "remove_version", lambda self, scene_id, version: None)
    return seen


def _writes_of_a_commit(template: Path, tmp_path: Path, monkeypatch) -> int:
    root = tmp_path / "count"
    shutil.copytree(template, root)
    with monkeypatch.context() as patch:
        seen = _scene_writes(ArtifactStore, patch, fail_at=None, kill=False)
        _new_run(ArtifactStore(f"file://{root}"))
    assert seen[-1].endswith("/manifest.json") and len(seen) == COMMIT_WRITES
    return len(seen)


@pytest.mark.parametrize("kill", [False, True], ids=["error", "killed"])
def test_a_commit_stopped_at_any_write_then_rerun_is_consistent(template, tmp_path, monkeypatch, kill):
    writes = _writes_of_a_commit(template, tmp_path, monkeypatch)
    for fail_at in range(writes):
        root = tmp_path / f"{'kill' if kill else 'error'}{fail_at}"
        shutil.copytree(template, root)
        store = ArtifactStore(f"file://{root}")
        old = store.read_manifest("boxes")
        with monkeypatch.context() as patch:
            _scene_writes(ArtifactStore, patch, fail_at=fail_at, kill=kill)
            with pytest.raises((StorageError, _Killed)):
                _new_run(store)
        # The old result stands, whole; what the stopped commit wrote is not reachable from it.
        assert store.read_manifest("boxes") == old
        assert len(assert_consistent(store, "boxes").objects) == 3
        assert partial_files(str(root)) == []
        if not kill:
            assert stray_files(store, "boxes") == set()  # a failing commit removed its version
        new = _new_run(store)
        assert assert_consistent(store, "boxes") == new
        assert len(new.objects) == 1 and new.stages["register"].version == "2"
        if kill:  # what the killed commit left is an orphan version, collected once old
            store.collect_garbage("boxes", older_than_s=0)
        assert stray_files(store, "boxes") == set()  # no obj_001/obj_002 of the three-box run


def test_a_commit_killed_right_after_its_install_keeps_its_files(template, tmp_path, monkeypatch):
    root = tmp_path / "store"
    shutil.copytree(template, root)
    store = ArtifactStore(f"file://{root}")
    old = store.read_manifest("boxes")

    def killed(self, replaced, new):
        raise _Killed("after the install, before the replaced version is removed")

    with monkeypatch.context() as patch:
        patch.setattr(ArtifactStore, "_remove_replaced", killed)
        with pytest.raises(_Killed):
            _new_run(store)
    new = assert_consistent(store, "boxes")  # the install landed, and its files were kept
    assert new.version != old.version and len(new.objects) == 1
    assert stray_files(store, "boxes") == {
        key for key in store.list(store.version_prefix("boxes", old.version))
    }  # the replaced version, reachable from nothing
    store.collect_garbage("boxes", older_than_s=0)
    assert stray_files(store, "boxes") == set()


# --------------------------------------------------------------------------- disk full
class FullMemoryFileSystem(MemoryFileSystem):
    """memory:// whose scene folders sit on a disk with a byte budget: a write past it raises
    ENOSPC. ``sizes`` records each scene write's size."""

    protocol = "fullmem"
    budget: int | None = None
    written = 0
    sizes: list[int] = []

    def pipe_file(self, path, value, mode="overwrite", **kwargs):
        cls = type(self)
        if "/scenes/" in path:
            if cls.budget is not None and cls.written + len(value) > cls.budget:
                raise OSError(errno.ENOSPC, "No space left on device", path)
            cls.written += len(value)
            cls.sizes.append(len(value))
        return super().pipe_file(path, value, mode=mode, **kwargs)


fsspec.register_implementation("fullmem", FullMemoryFileSystem, clobber=True)


def test_a_full_disk_fails_the_commit_cleanly(monkeypatch):
    monkeypatch.setattr(FullMemoryFileSystem, "sizes", [])
    _new_run(ArtifactStore(f"fullmem://measure-{uuid.uuid4().hex}"))
    sizes = list(FullMemoryFileSystem.sizes)
    assert len(sizes) == COMMIT_WRITES
    for stop in range(COMMIT_WRITES):  # the disk fills half-way through each of the commit's writes
        store = ArtifactStore(f"fullmem://full-{uuid.uuid4().hex}")
        _new_run(store)
        old = _old_run(store)
        monkeypatch.setattr(FullMemoryFileSystem, "written", 0)
        monkeypatch.setattr(FullMemoryFileSystem, "budget", sum(sizes[:stop]) + sizes[stop] // 2)
        with pytest.raises(StorageError, match="No space left"):
            _new_run(store)
        monkeypatch.setattr(FullMemoryFileSystem, "budget", None)
        assert store.read_manifest("boxes") == old
        assert len(assert_consistent(store, "boxes").objects) == 3
        assert stray_files(store, "boxes") == set()  # nothing half-written stays in the scene
        assert len(_new_run(store).objects) == 1  # space again: the rerun commits
        assert_consistent(store, "boxes")
        assert stray_files(store, "boxes") == set()


def test_a_full_local_disk_leaves_no_partial_file(template, tmp_path, monkeypatch):
    root = tmp_path / "store"
    shutil.copytree(template, root)
    store = ArtifactStore(f"file://{root}")
    old = store.read_manifest("boxes")
    real_fsync = os.fsync

    failed = []

    def full(descriptor):
        path = os.readlink(f"/proc/self/fd/{descriptor}")
        if "/scenes/" in path and os.fstat(descriptor).st_size > 2000:  # the preview and scene.glb are bigger
            failed.append(path)
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(descriptor)

    with monkeypatch.context() as patch:
        patch.setattr(os, "fsync", full)
        with pytest.raises(StorageError, match="No space left"):
            _new_run(store)
    assert failed and failed[0].endswith(".partial")  # it failed inside the commit's temporary file
    assert store.read_manifest("boxes") == old
    assert partial_files(str(root)) == []
    assert stray_files(store, "boxes") == set()


# --------------------------------------------------------------------------- concurrent writers
def test_twenty_concurrent_commits_of_one_scene_are_consistent(template, tmp_path, monkeypatch):
    """As two runs of one scene do: registration differs by ~1e-14 between runs, so all write."""
    root = tmp_path / "store"
    shutil.copytree(template, root)
    store = ArtifactStore(f"file://{root}")
    captured = {}
    real = export.commit_scene

    def capture(*args, **named):
        captured["args"], captured["named"] = args, named
        return real(*args, **named)

    with monkeypatch.context() as patch:
        patch.setattr(export, "commit_scene", capture)
        _new_run(store)
    store_arg, frame_ref, config, segmentation, registered, selection, status, message, timings = captured["args"]

    def nudged(index: int):
        out = []
        for result in registered:
            matrix = result.pose.as_matrix()
            matrix[0, 3] += 1e-14 * (index + 1)
            out.append(result.model_copy(update={"pose": Pose.from_matrix(matrix)}))
        return out

    go = threading.Barrier(20)
    manifests, errors = [], []

    def write(index: int) -> None:
        try:
            go.wait()
            mine = ArtifactStore(f"file://{root}")  # each run has its own store object, as processes do
            manifests.append(export.commit_scene(mine, frame_ref, config, segmentation, nudged(index), selection, status, f"run {index}", timings, **captured["named"]))
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(20)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert len({m.files["poses"].sha256 for m in manifests}) == 20  # twenty different contents
    assert assert_consistent(store, "boxes") in manifests
    assert stray_files(store, "boxes") == set()  # every replaced version was removed
    assert partial_files(str(root)) == []


def test_a_step_killed_while_writing_leaves_no_temporary_file_after_its_rerun(tmp_path):
    store = ArtifactStore(f"file://{tmp_path}/out")
    first = _old_run(store)
    register = next(k for k in store.list("artifacts/register") if k.endswith("/result.json"))
    store.delete(register)  # as if the run had been killed while it wrote this step
    killed_write(store.url, register.replace("result.json", "mesh.ply"))
    [depth] = [k for k in store.list("artifacts/ingest") if k.endswith("/depth.npy")]
    killed_write(store.url, depth)  # or while it ingested the frame
    assert len(partial_files(str(tmp_path))) == 2

    second = _old_run(store)
    assert {t.stage: t.calls for t in second.timings}["register"] == 1
    assert partial_files(str(tmp_path)) == []
    assert_consistent(store, first.scene_id)
