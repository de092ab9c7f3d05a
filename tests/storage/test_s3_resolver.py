"""The one resolver of fsspec options: a block's, the run's, or the environment's, for any URL."""

from __future__ import annotations

from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.s3 import s3_options_scope, storage_options

ENV = {"SCENECOMPLETE_S3_ENDPOINT": "http://127.0.0.1:9", "AWS_ACCESS_KEY_ID": "envkey", "AWS_SECRET_ACCESS_KEY": "envsecret"}


def test_s3_urls_take_the_given_options_then_the_runs_then_the_environments():
    from_env = storage_options("s3://bucket/data", environ=ENV)
    assert from_env["endpoint_url"] == "http://127.0.0.1:9" and from_env["key"] == "envkey"
    block = {"endpoint_url": "http://block:1", "key": "blockkey", "secret": "blocksecret"}
    with s3_options_scope(block):
        scoped = storage_options("s3://bucket/data", environ=ENV)
        assert scoped["endpoint_url"] == "http://block:1" and scoped["use_listings_cache"] is False
        assert storage_options("s3://bucket/data", {"endpoint_url": "http://given:2"})["endpoint_url"] == "http://given:2"
        assert storage_options("/local/path") == {} and storage_options("memory://x") == {}
    assert storage_options("s3://bucket/data", environ=ENV)["key"] == "envkey"  # the scope has ended
    assert "blocksecret" not in repr(scoped)


def test_a_store_opened_inside_a_run_scope_uses_its_options():
    with s3_options_scope({"endpoint_url": "http://block:1", "key": "k", "secret": "s"}):
        store = ArtifactStore("s3://bucket/out")
    assert store.s3_options["endpoint_url"] == "http://block:1"
    assert ArtifactStore("memory://resolver-test").s3_options is None
