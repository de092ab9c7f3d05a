"""The artifact store on memory:// and file://: keys, round trips, atomicity, manifests."""

from __future__ import annotations

import os
import threading
import uuid

import numpy as np
import pytest
import trimesh

from scenecomplete.errors import ArtifactNotFound, InputError, StorageError
from scenecomplete.model import SceneManifest, SceneStatus
from scenecomplete.storage import ArtifactStore, artifact_digest, artifact_key, canonical_json
from scenecomplete.storage.store import _HOST
from tests.support.scenes import killed_write, partial_files


@pytest.fixture(params=["memory", "file"])
def store(request, tmp_path) -> ArtifactStore:
    if request.param == "memory":
        return ArtifactStore(f"memory://store-{uuid.uuid4().hex}")
    return ArtifactStore(f"file://{tmp_path}/store")


class TestKeys:
    def test_same_inputs_same_key(self):
        a = artifact_digest(stage="segment", backend="geometric", version="1", inputs=["h1"], params={"a": 1.0, "b": [1, 2]}, seed=0)
        b = artifact_digest(stage="segment", backend="geometric", version="1", inputs=["h1"], params={"b": [1, 2], "a": 1.0}, seed=0)
        assert a == b

    @pytest.mark.parametrize(
        "change",
        [
            {"stage": "inpaint"},
            {"backend": "other"},
            {"version": "2"},
            {"inputs": ["h2"]},
            {"params": {"a": 1.5}},
            {"seed": 1},
        ],
    )
    def test_any_change_changes_the_key(self, change):
        base = dict(stage="segment", backend="geometric", version="1", inputs=["h1"], params={"a": 1.0}, seed=0)
        assert artifact_digest(**base) != artifact_digest(**{**base, **change})

    def test_canonical_json_is_stable_for_numpy_and_order(self):
        assert canonical_json({"b": np.float32(0.5), "a": np.arange(2)}) == '{"a":[0,1],"b":0.5}'
        with pytest.raises(ValueError):
            canonical_json({"x": float("nan")})

    @pytest.mark.parametrize("name", ["../x.png", "/abs.png", "a//b.png", "a/./b.png", ""])
    def test_rejects_escaping_names(self, name):
        with pytest.raises(ValueError):
            artifact_key("segment", "geometric", "abc", name)

    def test_key_layout(self):
        assert artifact_key("segment", "geometric", "abc", "mask_0.png") == "artifacts/segment/geometric/abc/mask_0.png"


class TestRoundTrips:
    def test_bytes_and_reference(self, store):
        ref = store.put_bytes("a/b.json", b'{"x": 1}')
        assert ref.size == 8 and ref.media_type == "application/json"
        assert store.get_bytes(ref) == b'{"x": 1}'
        assert store.exists("a/b.json") and not store.exists("a/c.json")
        assert store.ref("a/b.json") == ref

    def test_images_masks_arrays(self, store):
        rng = np.random.default_rng(0)
        rgb = rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)
        depth16 = rng.integers(0, 65535, (5, 7), dtype=np.uint16)
        mask = rng.random((5, 7)) > 0.5
        points = rng.normal(size=(11, 3)).astype(np.float32)
        np.testing.assert_array_equal(store.get_image(store.put_image("i/rgb.png", rgb)), rgb)
        np.testing.assert_array_equal(store.get_image(store.put_image("i/d.png", depth16)), depth16)
        np.testing.assert_array_equal(store.get_mask(store.put_mask("i/m.png", mask)), mask)
        restored = store.get_array(store.put_array("i/p.npy", points))
        assert restored.dtype == np.float32
        np.testing.assert_array_equal(restored, points)

    def test_mesh_ply_and_glb(self, store):
        box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
        for key in ("m/box.ply", "m/box.glb"):
            restored = store.get_mesh(store.put_mesh(key, box))
            assert restored.is_watertight
            assert restored.volume == pytest.approx(0.006, rel=1e-6)

    def test_pickled_arrays_are_refused(self, store):
        payload = np.array([{"a": 1}], dtype=object)
        import io

        buffer = io.BytesIO()
        np.save(buffer, payload, allow_pickle=True)
        store.put_bytes("evil.npy", buffer.getvalue())
        with pytest.raises(InputError, match="evil.npy"):
            store.get_array("evil.npy")

    def test_missing_and_tampered(self, store):
        with pytest.raises(ArtifactNotFound, match="nope.png"):
            store.get_bytes("nope.png")
        ref = store.put_bytes("t/a.json", b"[1]")
        store.fs.pipe_file(store.path("t/a.json"), b"[2]")
        with pytest.raises(StorageError, match="recorded hash"):
            store.get_bytes(ref)

    def test_list_is_recursive_and_sorted(self, store):
        for key in ("p/b.json", "p/a.json", "p/q/c.json", "other.json"):
            store.put_json(key, [])
        assert store.list("p") == ["p/a.json", "p/b.json", "p/q/c.json"]
        assert store.list("missing") == []

    def test_unknown_format_refused(self, store):
        with pytest.raises(ValueError, match="open format"):
            store.put_bytes("x.pkl", b"\x80")


class TestAtomicity:
    def test_local_write_leaves_no_partial_file_on_failure(self, tmp_path, monkeypatch):
        store = ArtifactStore(str(tmp_path / "s"))
        store.put_bytes("k/a.json", b"[1]")

        def failing_replace(src, dst):
            raise OSError("disk full")

        monkeypatch.setattr(os, "replace", failing_replace)
        with pytest.raises(StorageError, match="disk full"):
            store.put_bytes("k/a.json", b"[2, 3]")
        monkeypatch.undo()
        assert store.get_bytes("k/a.json") == b"[1]"  # the old version is intact
        assert store.list("k") == ["k/a.json"]  # the temporary file is hidden from listings

    def test_temporary_files_of_killed_writers_are_removed_and_live_ones_kept(self, tmp_path):
        store = ArtifactStore(str(tmp_path / "s"))
        killed_write(store.url, "artifacts/generate/x/d1/mesh.ply")
        [killed] = partial_files(str(tmp_path))
        folder = os.path.dirname(killed)
        live = os.path.join(folder, f".mesh.ply.{uuid.uuid4().hex}.{os.getpid()}@{_HOST}.partial")
        foreign_young = os.path.join(folder, f".mesh.ply.{uuid.uuid4().hex}.123@another-host.partial")
        foreign_old = os.path.join(folder, f".mesh.ply.{uuid.uuid4().hex}.456@another-host.partial")
        for path in (live, foreign_young, foreign_old):
            open(path, "wb").close()
        two_hours_ago = os.path.getmtime(foreign_old) - 7200
        os.utime(foreign_old, (two_hours_ago, two_hours_ago))

        assert store.remove_stale_partials("artifacts") == 2
        assert sorted(partial_files(str(tmp_path))) == sorted([live, foreign_young])

    def test_concurrent_reader_sees_whole_versions(self, tmp_path):
        store = ArtifactStore(str(tmp_path / "s"))
        versions = [bytes([i]) * 2_000_000 for i in range(1, 6)]
        store.put_bytes("big.npy", versions[0])
        seen: set[bytes] = set()
        done = threading.Event()

        def read_until_done():
            while not done.is_set():
                data = store.get_bytes("big.npy")
                seen.add(data[:1] * len(data))
                assert data in versions

        reader = threading.Thread(target=read_until_done)
        reader.start()
        for version in versions[1:]:
            store.put_bytes("big.npy", version)
        done.set()
        reader.join()
        assert seen <= set(versions)


class TestManifests:
    def test_commit_and_read(self, store):
        mesh_ref = store.put_mesh(store.scene_key("s1", "objects/obj_0.ply"), trimesh.creation.icosphere())
        manifest = SceneManifest(scene_id="s1", status=SceneStatus.COMPLETE, profile="classical", files={"mesh/0": mesh_ref})
        assert store.read_manifest("s1") is None
        store.commit_manifest(manifest)
        assert store.read_manifest("s1") == manifest
        assert store.committed_scenes() == ["s1"]

    def test_refuses_manifest_naming_missing_files(self, store):
        ghost = store.put_json("ghost.json", {})
        store.delete("ghost.json")
        manifest = SceneManifest(scene_id="s2", status=SceneStatus.COMPLETE, profile="classical", files={"poses": ghost})
        with pytest.raises(StorageError, match="not stored"):
            store.commit_manifest(manifest)
        assert store.read_manifest("s2") is None

    def test_unsafe_scene_id(self, store):
        with pytest.raises(InputError):
            store.scene_key("../etc", "manifest.json")

    def test_store_pickles_as_its_url(self, store):
        import pickle

        copy = pickle.loads(pickle.dumps(store))
        assert copy.url == store.url
