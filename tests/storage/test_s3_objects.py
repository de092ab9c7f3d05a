"""Reads pinned to one object version, and content-addressed writes that skip a key already there.

On the loopback servers: rclone (no bucket versioning, ignores If-Match, answers with ETags)
and moto (versioning on request, honours If-Match).
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from scenecomplete.errors import ArtifactCorrupted, ArtifactNotFound
from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.objects import ObjectChanged, holds, pin_object, read_object, read_range
from tests.support.s3server import S3Bucket, S3Server, clear_s3fs_caches, moto_available

MIB = 2**20


def _blob(seed: int, size: int = 3 * MIB) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


@pytest.fixture
def moto_versioned(tmp_path):
    """A moto server and a bucket with versioning on (rclone's server has no versioning)."""
    if not moto_available():
        pytest.skip("moto[server] is not installed")
    clear_s3fs_caches()
    with S3Server(tmp_path / "moto", backend="moto") as server:
        bucket = server.create_bucket()
        server.client().put_bucket_versioning(Bucket=bucket, VersioningConfiguration={"Status": "Enabled"})
        yield S3Bucket(server, bucket)
    clear_s3fs_caches()


def _store(bucket: S3Bucket) -> ArtifactStore:
    return ArtifactStore(bucket.url("run"), bucket.storage_options())


# ---------------------------------------------------------------------------- pinned reads


def test_a_read_in_ranges_on_a_versioned_bucket_stays_on_its_version(moto_versioned):
    store = _store(moto_versioned)
    old, new = _blob(1), _blob(2)
    store.put_bytes("big.npy", old)
    path = store.path("big.npy")
    pin = pin_object(store.fs, path)
    assert pin.version_id  # the bucket keeps versions: the read names one
    first = read_range(store.fs, pin, 0, MIB)
    store.put_bytes("big.npy", new)  # replaced between two ranged GETs
    rest = read_range(store.fs, pin, MIB, pin.size)
    assert first + rest == old  # the version the read began with, not half of each
    assert read_object(store.fs, path, chunk=MIB) == new  # a new read takes the new version


def test_without_versions_a_changed_object_is_refused_never_mixed(s3_bucket):
    """rclone keeps no versions and ignores If-Match: the ETag of each answer gives the change away."""
    store = _store(s3_bucket)
    old, new = _blob(3), _blob(4)
    store.put_bytes("big.npy", old)
    path = store.path("big.npy")
    pin = pin_object(store.fs, path)
    assert pin.version_id is None and pin.etag
    first = read_range(store.fs, pin, 0, MIB)
    assert first == old[:MIB]
    store.put_bytes("big.npy", new)
    with pytest.raises(ObjectChanged, match="changed while it was read"):
        read_range(store.fs, pin, MIB, pin.size)
    assert read_object(store.fs, path, chunk=MIB) == new  # starts again, on the new version, whole


def test_reads_under_constant_overwrites_are_always_one_whole_version(s3_bucket):
    store = _store(s3_bucket)
    versions = [_blob(seed, 2 * MIB) for seed in (5, 6)]
    store.put_bytes("big.npy", versions[0])
    path = store.path("big.npy")
    stop = time.monotonic() + 2.0

    def overwrite() -> None:
        n = 0
        while time.monotonic() < stop:
            n += 1
            store.put_bytes("big.npy", versions[n % 2])
            time.sleep(0.05)  # room for some reads to finish whole; the others are refused

    writer = threading.Thread(target=overwrite)
    writer.start()
    reads = changed = 0
    try:
        while time.monotonic() < stop:
            try:
                data = read_object(store.fs, path, chunk=256 * 1024)
            except ObjectChanged:  # changed under every try: refused, which is fine; mixed is not
                changed += 1
                continue
            except FileNotFoundError:  # rclone answers 404 for a key mid-overwrite
                continue
            reads += 1
            assert data in versions
    finally:
        writer.join()
    assert reads > 0


def test_the_store_and_dataset_reads_go_through_the_pinned_read(s3_bucket):
    from scenecomplete.datasets.io import read_file_bytes

    store = _store(s3_bucket)
    data = _blob(7, 300_000)
    ref = store.put_bytes("inputs/x.npy", data)
    assert store.get_bytes(ref) == data
    s3_bucket.server.client().put_object(Bucket=s3_bucket.name, Key="data/scene/rgb.png", Body=data)
    from scenecomplete.storage.s3 import s3_options_scope

    with s3_options_scope(s3_bucket.storage_options()):
        assert read_file_bytes(s3_bucket.url("data/scene/rgb.png")) == data


# ---------------------------------------------------------------------------- content-addressed writes


def test_a_key_holding_the_bytes_is_not_written_again(s3_bucket):
    store = _store(s3_bucket)
    data = b"\x89PNG" + _blob(8, 5000)
    client = s3_bucket.server.client()
    key = f"{store.root.split('/', 1)[1]}/inputs/a.png"
    client.put_object(Bucket=s3_bucket.name, Key=key, Body=data, Metadata={"writer": "first"})
    ref = store.put_content("inputs/a.png", data)
    assert ref.size == len(data) and store.get_bytes(ref) == data
    metadata = client.head_object(Bucket=s3_bucket.name, Key=key)["Metadata"]
    assert {name.lower(): value for name, value in metadata.items()} == {"writer": "first"}  # untouched


@pytest.mark.parametrize("stored", ["truncated", "same size, other bytes", "empty"])
def test_a_partial_or_different_object_at_the_key_does_not_count(s3_bucket, stored):
    store = _store(s3_bucket)
    data = _blob(9, 5000)
    leftover = {"truncated": data[:1000], "same size, other bytes": bytes(len(data)), "empty": b""}[stored]
    store.put_bytes("inputs/b.png", leftover)
    assert not holds(store.fs, store.path("inputs/b.png"), data)
    ref = store.put_content("inputs/b.png", data)
    assert store.get_bytes(ref) == data


def test_local_content_writes_skip_a_whole_file_and_replace_anything_else(tmp_path):
    store = ArtifactStore(str(tmp_path / "store"))
    data = _blob(10, 5000)
    store.put_content("inputs/c.png", data)
    path = store.path("inputs/c.png")
    before = os.stat(path)
    store.put_content("inputs/c.png", data)
    after = os.stat(path)
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)  # not rewritten
    with open(path, "wb") as handle:  # cut short by hand
        handle.write(data[:10])
    store.put_content("inputs/c.png", data)
    assert store.get_bytes("inputs/c.png") == data
    # A killed writer's hidden temporary file is no key: it never counts as the key being there.
    (tmp_path / "store" / "inputs" / ".d.png.0123.1@h.partial").write_bytes(data)
    assert not store.exists("inputs/d.png")
    store.put_content("inputs/d.png", data)
    assert store.get_bytes("inputs/d.png") == data


def test_many_scenes_writing_and_reading_one_input_key_never_miss_it(s3_bucket):
    """The 10,000-scene check's failure: scenes rewrote one shared input PNG on rclone while
    others read it, and a GET mid-overwrite is a 404 there. Writers of a key that is there now
    leave it alone, so the readers always find it."""
    store = _store(s3_bucket)
    data = _blob(11, 2000)
    errors: list[BaseException] = []
    stop = time.monotonic() + 2.0

    def scene() -> None:
        while time.monotonic() < stop:
            try:
                ref = store.put_content("inputs/shared.png", data)
                store.get_bytes(ref)
            except (ArtifactNotFound, ArtifactCorrupted) as error:
                errors.append(error)

    threads = [threading.Thread(target=scene) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
