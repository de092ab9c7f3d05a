"""Content-addressed artifact storage over fsspec (``file://``, ``memory://``, ``s3://``)."""

from scenecomplete.storage.keys import artifact_digest, artifact_key, canonical_json, sha256_bytes
from scenecomplete.storage.store import ArtifactStore

__all__ = ["ArtifactStore", "artifact_digest", "artifact_key", "canonical_json", "sha256_bytes"]
