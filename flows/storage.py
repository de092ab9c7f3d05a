"""Where results go: an artifact store by URL, with S3 credentials from a block or the environment.

Secrets are never flow parameters — Prefect stores every flow run's parameters and shows them
in the UI. A flow takes the store's URL and, for object storage, the *name* of an
:class:`S3Storage` block; without one, ``s3://`` stores read the standard AWS variables
(``s3_options_from_env``). Either way the credentials are resolved inside the run.
"""

from __future__ import annotations

import fsspec
from prefect.blocks.core import Block
from pydantic import Field, SecretStr

from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.s3 import S3Options, s3_options_from_env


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


def open_store(url: str, storage_block: str | None = None) -> ArtifactStore:
    """The artifact store at ``url``; ``s3://`` stores get credentials from the named block or the environment."""
    if storage_block:
        return ArtifactStore(url, S3Storage.load(storage_block).storage_options())
    if fsspec.core.split_protocol(url)[0] in ("s3", "s3a"):
        return ArtifactStore(url, s3_options_from_env())
    return ArtifactStore(url)
