"""Scene commits at the store level: versioned files, compare-and-swap installs, cleanup.

Whatever the interleaving of writers, crashes and full disks, the manifest in place names only
files that are stored with the hashes it records, and nothing it reaches is left from another
commit.
"""

from __future__ import annotations

import errno
import multiprocessing
import os
import threading
import uuid
from pathlib import Path

import pytest

from scenecomplete.errors import ArtifactCorrupted, StorageError
from scenecomplete.model import SceneManifest, SceneStatus
from scenecomplete.storage import ArtifactStore
from tests.support.s3server import S3Bucket, S3Server, moto_available
from tests.support.scenes import assert_consistent, partial_files, stray_files

TRIALS = 20


@pytest.fixture(params=["memory", "file"])
def store(request, tmp_path) -> ArtifactStore:
    if request.param == "memory":
        return ArtifactStore(f"memory://commit-{uuid.uuid4().hex}")
    return ArtifactStore(f"file://{tmp_path}/store")


def _commit(store: ArtifactStore, scene: str, tag: str, objects: int = 2, *, go: threading.Barrier | None = None) -> SceneManifest:
    """What commit_scene does, in small: files under a fresh version, then the manifest."""
    version = store.new_scene_version()
    files = {
        f"mesh/{i}": store.put_bytes(store.version_key(scene, version, f"objects/obj_{i:03d}.ply"), f"ply {tag} {i}".encode())
        for i in range(objects)
    }
    meshes = [{"mesh": ref.key} for ref in files.values()]
    files["poses"] = store.put_json(store.version_key(scene, version, "poses.json"), {"tag": tag, "objects": meshes})
    manifest = SceneManifest(scene_id=scene, version=version, status=SceneStatus.COMPLETE, profile="test", files=files, message=tag)
    if go is not None:
        go.wait()  # every writer has its files; now they race for the manifest
    store.commit_manifest(manifest)
    return manifest


class TestVersions:
    def test_a_commit_replaces_the_previous_version_whole(self, store):
        first = _commit(store, "s", "first", objects=3)
        second = _commit(store, "s", "second", objects=1)
        assert store.read_manifest("s") == second
        assert assert_consistent(store, "s").message == "second"
        assert stray_files(store, "s") == set()  # obj_001 and obj_002 of the first run are gone
        assert not store.exists(first.files["mesh/0"].key)

    def test_refuses_a_file_outside_its_version(self, store):
        stray = store.put_bytes(store.scene_key("s", "poses.json"), b"{}")
        manifest = SceneManifest(scene_id="s", version=store.new_scene_version(), status=SceneStatus.COMPLETE, profile="t", files={"poses": stray})
        with pytest.raises(StorageError, match="outside its version"):
            store.commit_manifest(manifest)
        assert store.read_manifest("s") is None

    def test_a_manifest_from_before_versions_is_read_then_replaced_with_its_files(self, store):
        files = {
            "mesh/0": store.put_bytes(store.scene_key("s", "objects/obj_000.ply"), b"old mesh"),
            "poses": store.put_json(store.scene_key("s", "poses.json"), {"objects": [{"mesh": "scenes/s/objects/obj_000.ply"}]}),
        }
        store.put_bytes(store.scene_key("s", "objects/obj_001.ply"), b"stale, from a run before that")
        legacy = SceneManifest(schema_version=1, scene_id="s", status=SceneStatus.COMPLETE, profile="t", files=files)
        store.put_bytes(store.scene_key("s", "manifest.json"), legacy.model_dump_json(exclude={"version"}).encode())
        assert store.read_manifest("s") == legacy
        _commit(store, "s", "new")
        assert_consistent(store, "s")
        assert stray_files(store, "s") == set()

    def test_replace_if_refusing_writes_nothing(self, store):
        good = _commit(store, "s", "good")
        failed = SceneManifest(scene_id="s", status=SceneStatus.FAILED, profile="t", message="later failure")
        assert store.commit_manifest(failed, replace_if=lambda existing: existing is None) is None
        assert store.read_manifest("s") == good

    def test_an_unreadable_manifest_says_rerun(self, store):
        store.put_bytes(store.scene_key("s", "manifest.json"), b'{"scene_id": "s", "sta')
        with pytest.raises(ArtifactCorrupted, match="rerun the scene"):
            store.read_manifest("s")
        _commit(store, "s", "rerun")  # and a rerun replaces it
        assert_consistent(store, "s")


class TestGarbage:
    def test_orphans_go_once_old_and_the_current_version_never(self, store):
        current = _commit(store, "s", "current")
        orphan = store.new_scene_version()
        store.put_bytes(store.version_key("s", orphan, "poses.json"), b"{}")  # a commit killed mid-way
        assert store.collect_garbage("s") == []  # young: it may still be writing
        assert store.collect_garbage("s", older_than_s=0) == [orphan]
        assert store.collect_garbage("s", older_than_s=0) == []
        assert store.read_manifest("s") == current
        assert_consistent(store, "s")
        assert stray_files(store, "s") == set()

    def test_a_failed_local_write_leaves_no_partial_file(self, tmp_path, monkeypatch):
        store = ArtifactStore(f"file://{tmp_path}/store")
        real_fsync = os.fsync

        def full(descriptor):
            if os.fstat(descriptor).st_size > 100:
                raise OSError(errno.ENOSPC, "No space left on device")
            real_fsync(descriptor)

        monkeypatch.setattr(os, "fsync", full)
        store.put_bytes("small.txt", b"fits")
        with pytest.raises(StorageError, match="No space left"):
            store.put_bytes("big.txt", b"x" * 1000)
        assert not store.exists("big.txt")
        assert partial_files(str(tmp_path)) == []


# --------------------------------------------------------------------------- concurrent writers
def _race(store: ArtifactStore, scene: str, writers: int) -> list[SceneManifest]:
    go = threading.Barrier(writers)
    done: list[SceneManifest] = []
    errors: list[BaseException] = []

    def write(index: int) -> None:
        try:
            done.append(_commit(store, scene, f"writer {index}", objects=1 + index % 3, go=go))
        except BaseException as error:  # noqa: BLE001 - reported below, with the others
            errors.append(error)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(writers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    return done


def test_concurrent_writers_leave_one_consistent_manifest(store):
    for trial in range(TRIALS):
        scene = f"race{trial}"
        written = _race(store, scene, writers=4)
        manifest = assert_consistent(store, scene)
        assert manifest in written
        # The install is a compare-and-swap here, so every replaced version was known and removed.
        assert stray_files(store, scene) == set()


def _commit_in_process(url: str, scene: str, index: int, go) -> None:
    store = ArtifactStore(url)
    version = store.new_scene_version()
    files = {"poses": store.put_json(store.version_key(scene, version, "poses.json"), {"writer": index, "objects": []})}
    go.wait()
    store.commit_manifest(SceneManifest(scene_id=scene, version=version, status=SceneStatus.COMPLETE, profile="t", files=files))


def test_concurrent_processes_on_local_disk(tmp_path):
    url = f"file://{tmp_path}/store"
    context = multiprocessing.get_context("fork")
    for trial in range(5):
        go = context.Barrier(4)
        processes = [context.Process(target=_commit_in_process, args=(url, f"p{trial}", i, go)) for i in range(4)]
        for process in processes:
            process.start()
        for process in processes:
            process.join(30)
        assert [p.exitcode for p in processes] == [0, 0, 0, 0]
        store = ArtifactStore(url)
        assert_consistent(store, f"p{trial}")
        assert stray_files(store, f"p{trial}") == set()


@pytest.mark.s3
def test_concurrent_writers_on_s3(s3_bucket: S3Bucket):
    # The default test server (rclone) ignores conditional PUTs: the last install wins, and
    # since each manifest names only its own version, that is still consistent.
    store = ArtifactStore(s3_bucket.url("run"), s3_bucket.storage_options())
    for trial in range(TRIALS):
        scene = f"race{trial}"
        written = _race(store, scene, writers=3)
        assert assert_consistent(store, scene) in written
        store.collect_garbage(scene, older_than_s=0)  # versions whose replacement no one saw
        assert stray_files(store, scene) == set()
        assert_consistent(store, scene)


@pytest.fixture(scope="module")
def moto_server(tmp_path_factory) -> S3Server:
    if not moto_available():
        pytest.skip("moto is not installed")
    with S3Server(tmp_path_factory.mktemp("moto") / "data", backend="moto") as server:
        yield server


@pytest.mark.s3
class TestConditionalInstallOnS3:
    """moto honours If-Match / If-None-Match, as AWS S3 and MinIO do."""

    def _store(self, server: S3Server) -> ArtifactStore:
        return ArtifactStore(f"s3://{server.create_bucket()}/run", server.storage_options())

    def test_an_install_that_lost_the_race_looks_again(self, moto_server, monkeypatch):
        store = self._store(moto_server)
        _commit(store, "s", "first")
        real = ArtifactStore._read_with_etag
        interleaved = []

        def read_then_lose(self, key):
            found = real(self, key)
            if not interleaved:  # another run's install lands between our read and our PUT
                interleaved.append(None)
                interleaved[0] = _commit(ArtifactStore(store.url, store._storage_options), "s", "other")
            return found

        monkeypatch.setattr(ArtifactStore, "_read_with_etag", read_then_lose)
        mine = _commit(store, "s", "mine")
        assert store.read_manifest("s") == mine
        assert_consistent(store, "s")
        # The refused PUT made it read again and replace "other" knowingly: nothing is orphaned.
        assert stray_files(store, "s") == set()
        assert not store.exists(interleaved[0].files["poses"].key)

    def test_concurrent_writers_leave_nothing_behind(self, moto_server):
        store = self._store(moto_server)
        for trial in range(5):  # moto is slow; the 20 trials run against the default server above
            written = _race(store, f"race{trial}", writers=3)
            assert assert_consistent(store, f"race{trial}") in written
            assert stray_files(store, f"race{trial}") == set()


def test_no_partial_files_after_concurrent_local_commits(tmp_path: Path):
    store = ArtifactStore(f"file://{tmp_path}/store")
    _race(store, "s", writers=8)
    assert partial_files(str(tmp_path)) == []
