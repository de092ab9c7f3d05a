"""Where results go and datasets come from: S3 credentials from a block or the environment.

Secrets are never flow parameters — Prefect stores every flow run's parameters and shows them
in the UI. A flow takes the store's URL and, for object storage, the *name* of an
:class:`S3Storage` block; without one, ``s3://`` stores read the standard AWS variables
(``s3_options_from_env``). Either way the credentials are resolved inside the run, by the one
resolver the library reads every URL with (``scenecomplete.storage.s3.storage_options``): an
``s3://`` dataset is read from the same server, with the same block, as the results are written.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from prefect.blocks.core import Block
from pydantic import Field, SecretStr

from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.s3 import S3Options, s3_options_from_env, s3_options_scope, storage_options


class S3Storage(Block):
    """An S3-compatible object store for results: endpoint, region and a key pair.

    Save once (``S3Storage(endpoint_url=..., access_key_id=..., secret_access_key=...).save("results")``),
    then pass ``storage_block="results"`` to a flow. The key pair is stored encrypted by the
    Prefect server and shown masked in the UI and in ``repr``.
    """

    _block_type_name = "SceneComplete S3 Storage"
    _block_type_slug = "scenecomplete-s3-storage"
    _description = "S3-compatible object storage for SceneComplete results (endpoint, region, key pair)."

    endpoint_url: str | None = Field(default=None, description="http(s) endpoint of a non-AWS server; None for AWS.")
    region: str | None = Field(default=None, description="Region name, e.g. us-east-1.")
    access_key_id: SecretStr | None = Field(default=None, description="Access key id (None: the AWS credential chain).")
    secret_access_key: SecretStr | None = Field(default=None, description="Secret access key.")

    def storage_options(self) -> S3Options:
        """s3fs options for this server; the environment's variables are not consulted."""
        env: dict[str, str] = {}
        if self.endpoint_url:
            env["SCENECOMPLETE_S3_ENDPOINT"] = self.endpoint_url
        if self.region:
            env["AWS_REGION"] = self.region
        if self.access_key_id is not None:
            env["AWS_ACCESS_KEY_ID"] = self.access_key_id.get_secret_value()
        if self.secret_access_key is not None:
            env["AWS_SECRET_ACCESS_KEY"] = self.secret_access_key.get_secret_value()
        return s3_options_from_env(env)  # the same validation as the environment path


def block_options(storage_block: str | None) -> S3Options | None:
    """The S3 options of the named block (None without a name: the environment's are used)."""
    if not storage_block:
        return None
    block = S3Storage.load(storage_block)
    assert isinstance(block, S3Storage)  # Prefect gives a coroutine only in async code; this is sync
    return block.storage_options()


def open_store(url: str, storage_block: str | None = None) -> ArtifactStore:
    """The artifact store at ``url``; ``s3://`` stores get credentials from the named block or the environment."""
    return ArtifactStore(url, storage_options(url, block_options(storage_block)))


@contextmanager
def run_storage(out_url: str, storage_block: str | None = None) -> Iterator[ArtifactStore]:
    """The run's store, with every ``s3://`` URL read inside the block (the dataset's too) on the
    same server and credentials: the block's, else the environment's."""
    s3 = block_options(storage_block)
    with s3_options_scope(s3):
        yield ArtifactStore(out_url, storage_options(out_url, s3))
