"""The artifact store: immutable, content-addressed artifacts and committed scene manifests.

Layout under the store's root URL::

    artifacts/<stage>/<backend>/<digest>/<name>   one computation's outputs (see keys.py)
    inputs/<sha256>.<ext>                          frames copied in, by content
    scenes/<scene_id>/manifest.json                written last: the scene exists iff this does
    scenes/<scene_id>/{scene.glb, poses.json, preview.png, objects/...}

Every write is atomic: a reader sees the whole new object or the old one, never a prefix.
On a local filesystem that is a temporary file renamed into place; on object stores a single
PUT (or a completed multipart upload) is atomic by the protocol.
"""

from __future__ import annotations

import os
import uuid
from typing import TYPE_CHECKING, Any, TypeVar

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem
from pydantic import BaseModel

from scenecomplete.errors import ArtifactNotFound, StorageError
from scenecomplete.model import ArtifactRef, SceneManifest
from scenecomplete.storage import codecs
from scenecomplete.storage.keys import check_relative_key, sha256_bytes
from scenecomplete.storage.s3 import S3Options
from scenecomplete.validation import check_scene_id

if TYPE_CHECKING:
    import trimesh

ModelT = TypeVar("ModelT", bound=BaseModel)

MANIFEST_NAME = "manifest.json"

# Errors from the filesystem layer that say nothing about the data: worth a retry. s3fs lets
# botocore's connection errors through unwrapped, and they are not OSErrors.
_TRANSIENT: tuple[type[BaseException], ...] = (OSError, TimeoutError, ConnectionError)
try:
    from botocore.exceptions import ConnectionError as _BotoConnectionError
    from botocore.exceptions import HTTPClientError as _BotoHTTPClientError

    _TRANSIENT += (_BotoConnectionError, _BotoHTTPClientError)
except ImportError:  # pragma: no cover - botocore comes with s3fs
    pass


class ArtifactStore:
    """Artifacts and manifests under one fsspec URL.

    Args:
        url: root URL, e.g. ``file:///data/out``, ``memory://run1``, ``s3://bucket/prefix``,
            or a plain local path.
        storage_options: passed to fsspec (for S3: ``endpoint_url``, ``key``, ``secret``, ...).
            Credentials default to the environment; they are never logged or stored.
    """

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None) -> None:
        self.url = url.rstrip("/")
        # A dict whose repr masks secrets, keys and tokens, here and in every process it is pickled to.
        self._storage_options = S3Options(storage_options or {})
        if fsspec.core.split_protocol(self.url)[0] in ("s3", "s3a"):
            # A cached listing would hide objects that other workers wrote after it was taken.
            self._storage_options.setdefault("use_listings_cache", False)
        self.fs, root = fsspec.core.url_to_fs(self.url, **self._storage_options)
        self.root = root.rstrip("/")
        self._local = isinstance(self.fs, LocalFileSystem)
        if self._local:
            os.makedirs(self.root, exist_ok=True)

    def __repr__(self) -> str:
        return f"ArtifactStore({self.url!r})"

    def __reduce__(self):  # A store travels between processes as its URL, never as a socket.
        return (ArtifactStore, (self.url, self._storage_options))

    # ------------------------------------------------------------------ paths
    def path(self, key: str) -> str:
        """Filesystem path of a key (for fsspec calls)."""
        check_relative_key(key)
        return f"{self.root}/{key}"

    def uri(self, key: str) -> str:
        """A URL a user can open with ordinary tools."""
        return f"{self.url}/{check_relative_key(key)}"

    # ------------------------------------------------------------------ bytes
    def exists(self, key: str) -> bool:
        try:
            return bool(self.fs.exists(self.path(key)))
        except _TRANSIENT as error:
            raise StorageError(f"cannot check {self.uri(key)}: {error}") from error

    def put_bytes(self, key: str, data: bytes, media_type: str | None = None) -> ArtifactRef:
        """Store ``data`` at ``key`` atomically and return a reference with its hash."""
        path = self.path(key)
        media_type = media_type or codecs.media_type_for(key)  # refuse a non-open format before writing
        try:
            if self._local:
                directory = os.path.dirname(path)
                os.makedirs(directory, exist_ok=True)
                temporary = os.path.join(directory, f".{os.path.basename(path)}.{uuid.uuid4().hex}.partial")
                with open(temporary, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())
                os.replace(temporary, path)
            else:
                self.fs.pipe_file(path, data)
        except PermissionError:
            raise  # wrong credentials or permissions: not transient, retrying cannot help
        except _TRANSIENT as error:
            raise StorageError(f"cannot write {self.uri(key)}: {error}") from error
        return ArtifactRef(key=key, sha256=sha256_bytes(data), media_type=media_type, size=len(data))

    def get_bytes(self, key_or_ref: str | ArtifactRef) -> bytes:
        """Read an artifact; with a reference, its hash is verified."""
        key = key_or_ref.key if isinstance(key_or_ref, ArtifactRef) else key_or_ref
        try:
            data = self.fs.cat_file(self.path(key))
        except FileNotFoundError as error:
            raise ArtifactNotFound(f"{self.uri(key)} does not exist") from error
        except _TRANSIENT as error:
            raise StorageError(f"cannot read {self.uri(key)}: {error}") from error
        if isinstance(key_or_ref, ArtifactRef) and sha256_bytes(data) != key_or_ref.sha256:
            raise StorageError(
                f"{self.uri(key)} does not match its recorded hash: it was changed after it was written"
            )
        return data

    def ref(self, key: str) -> ArtifactRef:
        """A reference to an existing artifact (reads it to hash it)."""
        data = self.get_bytes(key)
        return ArtifactRef(key=key, sha256=sha256_bytes(data), media_type=codecs.media_type_for(key), size=len(data))

    def delete(self, key: str) -> None:
        try:
            self.fs.rm_file(self.path(key))
        except FileNotFoundError:
            pass
        except _TRANSIENT as error:
            raise StorageError(f"cannot delete {self.uri(key)}: {error}") from error

    def list(self, prefix: str = "") -> list[str]:
        """Keys below ``prefix`` (recursive), sorted; temporary files are not listed."""
        base = f"{self.root}/{prefix}".rstrip("/")
        try:
            found = self.fs.find(base)
        except FileNotFoundError:
            return []
        except _TRANSIENT as error:
            raise StorageError(f"cannot list {self.url}/{prefix}: {error}") from error
        keys = []
        for path in found:
            key = path[len(self.root) + 1 :] if path.startswith(self.root + "/") else path.lstrip("/")
            if not os.path.basename(key).startswith("."):
                keys.append(key)
        return sorted(keys)

    # ------------------------------------------------------------------ typed helpers
    def put_image(self, key: str, image: np.ndarray) -> ArtifactRef:
        return self.put_bytes(key, codecs.encode_png(image), "image/png")

    def get_image(self, key_or_ref: str | ArtifactRef) -> np.ndarray:
        return codecs.decode_png(self.get_bytes(key_or_ref), self._describe(key_or_ref))

    def put_mask(self, key: str, mask: np.ndarray) -> ArtifactRef:
        return self.put_image(key, np.asarray(mask, dtype=bool))

    def get_mask(self, key_or_ref: str | ArtifactRef) -> np.ndarray:
        return self.get_image(key_or_ref) > 127

    def put_array(self, key: str, array: np.ndarray) -> ArtifactRef:
        return self.put_bytes(key, codecs.encode_npy(array), "application/x-npy")

    def get_array(self, key_or_ref: str | ArtifactRef) -> np.ndarray:
        return codecs.decode_npy(self.get_bytes(key_or_ref), self._describe(key_or_ref))

    def put_mesh(self, key: str, mesh: "trimesh.Trimesh") -> ArtifactRef:
        if key.endswith(".glb"):
            return self.put_bytes(key, mesh.export(file_type="glb"), "model/gltf-binary")
        return self.put_bytes(key, codecs.encode_ply(mesh), "model/ply")

    def get_mesh(self, key_or_ref: str | ArtifactRef) -> "trimesh.Trimesh":
        key = key_or_ref.key if isinstance(key_or_ref, ArtifactRef) else key_or_ref
        return codecs.decode_mesh(self.get_bytes(key_or_ref), key.rsplit(".", 1)[-1], self._describe(key_or_ref))

    def put_json(self, key: str, document: Any) -> ArtifactRef:
        return self.put_bytes(key, codecs.encode_json(document), "application/json")

    def get_json(self, key_or_ref: str | ArtifactRef) -> Any:
        return codecs.decode_json(self.get_bytes(key_or_ref), self._describe(key_or_ref))

    def put_model(self, key: str, model: BaseModel) -> ArtifactRef:
        return self.put_bytes(key, model.model_dump_json(indent=2).encode(), "application/json")

    def get_model(self, key_or_ref: str | ArtifactRef, model_type: type[ModelT]) -> ModelT:
        return model_type.model_validate_json(self.get_bytes(key_or_ref))

    def _describe(self, key_or_ref: str | ArtifactRef) -> str:
        key = key_or_ref.key if isinstance(key_or_ref, ArtifactRef) else key_or_ref
        return self.uri(key)

    # ------------------------------------------------------------------ scenes
    @staticmethod
    def scene_prefix(scene_id: str) -> str:
        return f"scenes/{check_scene_id(scene_id, 'scene id')}"

    def scene_key(self, scene_id: str, name: str) -> str:
        return check_relative_key(f"{self.scene_prefix(scene_id)}/{name}")

    def commit_manifest(self, manifest: SceneManifest) -> ArtifactRef:
        """Write a scene's manifest — the last write of a scene, after every file it names.

        Refuses to commit a manifest naming a file the store does not hold.
        """
        for role, ref in manifest.files.items():
            if not self.exists(ref.key):
                raise StorageError(f"manifest of {manifest.scene_id} names {role}={ref.key}, which is not stored")
        return self.put_model(self.scene_key(manifest.scene_id, MANIFEST_NAME), manifest)

    def read_manifest(self, scene_id: str) -> SceneManifest | None:
        """The committed manifest of a scene, or None if the scene was never committed."""
        key = self.scene_key(scene_id, MANIFEST_NAME)
        try:
            return self.get_model(key, SceneManifest)
        except ArtifactNotFound:
            return None

    def committed_scenes(self) -> list[str]:
        """Scene ids that have a committed manifest."""
        return sorted(
            key.split("/")[1] for key in self.list("scenes") if key.endswith(f"/{MANIFEST_NAME}") and key.count("/") == 2
        )
