"""The artifact store: immutable, content-addressed artifacts and committed scene manifests.

Layout under the store's root URL::

    artifacts/<stage>/<backend>/<digest>/<name>   one computation's outputs (see keys.py)
    artifacts/<stage>/<backend>/<digest>/result.json + result.sha256   a step's result, checked
    inputs/<sha256>.<ext>                          frames copied in, by content
    scenes/<scene_id>/manifest.json                written last: the scene exists iff this does
    scenes/<scene_id>/v/<version>/{scene.glb, poses.json, preview.png, objects/...}

Every write is atomic: a reader sees the whole new object or the old one, never a prefix.
On a local filesystem that is a temporary file renamed into place; on object stores a single
PUT (or a completed multipart upload) is atomic by the protocol.

A scene's files are written under a fresh version folder that no other commit uses, and the
manifest, installed last, names only the files of its own version. Whichever of two concurrent
commits installs last therefore leaves a manifest whose hashes match, with no lock needed for
that; the install is still a compare-and-swap where the filesystem offers one (a lock file on
local disks, a conditional PUT on S3), so that the version a commit replaced is known exactly
and removed. Versions that no manifest names (a commit killed half-way) are removed by the next
commit of the scene once they are older than :data:`ORPHAN_AGE_S`. See docs/storage.md.
"""

from __future__ import annotations

import builtins
import logging
import os
import re
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from types import ModuleType
from typing import TYPE_CHECKING, Any, TypeVar

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem
from pydantic import BaseModel

from scenecomplete.errors import ArtifactCorrupted, ArtifactNotFound, StorageError
from scenecomplete.model import ArtifactRef, SceneManifest
from scenecomplete.storage import codecs
from scenecomplete.storage.keys import check_relative_key, sha256_bytes
from scenecomplete.storage.objects import holds, read_object
from scenecomplete.storage.objects import precondition_failed as _precondition_failed
from scenecomplete.storage.s3 import S3Options, is_s3_url
from scenecomplete.storage.s3 import storage_options as url_options
from scenecomplete.validation import check_scene_id

fcntl: ModuleType | None
try:
    import fcntl
except ImportError:  # pragma: no cover - not on Windows
    fcntl = None

if TYPE_CHECKING:
    import trimesh

ModelT = TypeVar("ModelT", bound=BaseModel)

MANIFEST_NAME = "manifest.json"
VERSIONS_DIR = "v"
# Held around a local manifest install; a dot name, so listings skip it.
LOCK_NAME = ".manifest.lock"
# A version folder no manifest names is a commit in progress or one that died. Commits take
# seconds; an hour leaves room for a slow store and clocks of different machines a little apart.
ORPHAN_AGE_S = 3600.0

# A local write's temporary file names its writer, so that one left by a killed process is
# removed at once; one from another host (a shared filesystem) waits out ORPHAN_AGE_S.
_HOST = re.sub(r"[^A-Za-z0-9-]", "_", socket.gethostname())[:64]

_INSTALL_ATTEMPTS = 50

log = logging.getLogger(__name__)

# memory:// lives in this process, so a process-wide lock per scene is a true compare-and-swap.
_memory_locks: dict[str, threading.Lock] = {}
_memory_locks_guard = threading.Lock()
# Striped, so that the locks of a dataset's many content keys take no memory per key.
_content_locks = tuple(threading.Lock() for _ in range(64))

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
        # Without options, an s3:// store is resolved as a dataset URL is (the run's, else the environment's);
        # either way a cached listing would hide objects that other workers wrote after it was taken.
        if is_s3_url(self.url):
            self._storage_options = url_options(self.url, storage_options)
        else:
            self._storage_options = S3Options(storage_options or {})
        self.fs, root = fsspec.core.url_to_fs(self.url, **self._storage_options)
        self.root = root.rstrip("/")
        self._local = isinstance(self.fs, LocalFileSystem)
        self._s3 = is_s3_url(self.url)
        if self._local:
            os.makedirs(self.root, exist_ok=True)

    def __repr__(self) -> str:
        return f"ArtifactStore({self.url!r})"

    @property
    def s3_options(self) -> S3Options | None:
        """The S3 options this store was opened with (None for a store not on S3)."""
        return self._storage_options if is_s3_url(self.url) else None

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
                name = f".{os.path.basename(path)}.{uuid.uuid4().hex}.{os.getpid()}@{_HOST}.partial"
                temporary = os.path.join(directory, name)
                try:
                    with open(temporary, "wb") as handle:
                        handle.write(data)
                        handle.flush()
                        os.fsync(handle.fileno())
                    os.replace(temporary, path)
                except BaseException:
                    # A full disk or an interrupt must not leave a hidden file nobody removes.
                    with _suppress_os_error():
                        os.remove(temporary)
                    raise
            else:
                self.fs.pipe_file(path, data)
        except PermissionError:
            raise  # wrong credentials or permissions: not transient, retrying cannot help
        except _TRANSIENT as error:
            raise StorageError(f"cannot write {self.uri(key)}: {error}") from error
        return ArtifactRef(key=key, sha256=sha256_bytes(data), media_type=media_type, size=len(data))

    def put_content(self, key: str, data: bytes, media_type: str | None = None) -> ArtifactRef:
        """:meth:`put_bytes` for a key that names its content (``inputs/<sha256>.png``, a
        deterministic step's output): a key already holding exactly ``data`` is not written again.

        Many scenes share such keys, and rewriting one is not only wasted: on a server whose
        overwrite is not atomic for readers (``rclone serve s3``), a scene reading the key while
        another rewrites it finds it missing. Only a whole object with these bytes counts
        (:func:`~scenecomplete.storage.objects.holds`); anything else at the key is replaced.
        Writers of one key in this process take turns, so only the first of them writes.
        """
        media_type = media_type or codecs.media_type_for(key)
        with _content_locks[hash((self.url, key)) % len(_content_locks)]:
            try:
                if holds(self.fs, self.path(key), data):
                    return ArtifactRef(key=key, sha256=sha256_bytes(data), media_type=media_type, size=len(data))
            except PermissionError:
                raise
            except _TRANSIENT as error:
                raise StorageError(f"cannot check {self.uri(key)}: {error}") from error
            return self.put_bytes(key, data, media_type)

    def get_bytes(self, key_or_ref: str | ArtifactRef) -> bytes:
        """Read an artifact; with a reference, its hash is verified."""
        key = key_or_ref.key if isinstance(key_or_ref, ArtifactRef) else key_or_ref
        try:
            # On S3, one version of the object even where the read takes several requests.
            data = read_object(self.fs, self.path(key)) if self._s3 else self.fs.cat_file(self.path(key))
        except FileNotFoundError as error:
            raise ArtifactNotFound(f"{self.uri(key)} does not exist") from error
        except _TRANSIENT as error:
            raise StorageError(f"cannot read {self.uri(key)}: {error}") from error
        if isinstance(key_or_ref, ArtifactRef) and sha256_bytes(data) != key_or_ref.sha256:
            raise ArtifactCorrupted(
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
            return self.put_bytes(key, mesh.export(file_type="glb"), "model/gltf-binary")  # type: ignore[arg-type]  # GLB is bytes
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

    @staticmethod
    def new_scene_version() -> str:
        """A version id no other commit uses: the UTC time it was made (its age is read from it)
        and 64 random bits."""
        return f"{datetime.now(timezone.utc):%Y%m%dT%H%M%S%fZ}-{uuid.uuid4().hex[:16]}"

    def version_prefix(self, scene_id: str, version: str) -> str:
        """``scenes/<scene_id>/v/<version>``: the folder one commit writes a scene's files into."""
        return self.scene_key(scene_id, f"{VERSIONS_DIR}/{version}")

    def version_key(self, scene_id: str, version: str, name: str) -> str:
        return check_relative_key(f"{self.version_prefix(scene_id, version)}/{name}")

    def commit_manifest(
        self, manifest: SceneManifest, *, replace_if: Callable[[SceneManifest | None], bool] | None = None
    ) -> ArtifactRef | None:
        """Install a scene's manifest — the last write of a scene, after every file it names.

        Refuses a manifest naming a file the store does not hold, or (for a versioned manifest)
        a file outside its own version folder. ``replace_if`` is asked, inside the
        compare-and-swap, whether the manifest in place may be replaced; when it says no,
        nothing is written and None is returned. After the install the version it replaced is
        removed, and so are orphaned versions older than :data:`ORPHAN_AGE_S`.
        """
        for role, ref in manifest.files.items():
            if not self.exists(ref.key):
                raise StorageError(f"manifest of {manifest.scene_id} names {role}={ref.key}, which is not stored")
        if manifest.version is not None:
            own = self.version_prefix(manifest.scene_id, manifest.version) + "/"
            for role, ref in manifest.files.items():
                if not ref.key.startswith(own):
                    raise StorageError(
                        f"manifest of {manifest.scene_id} version {manifest.version} names {role}={ref.key}, "
                        "which is outside its version folder"
                    )
        key = self.scene_key(manifest.scene_id, MANIFEST_NAME)
        data = manifest.model_dump_json(indent=2).encode()
        replaced, committed = self._install(key, data, manifest.scene_id, replace_if)
        if committed is None:
            return None
        self._remove_replaced(replaced, manifest)
        try:
            self.collect_garbage(manifest.scene_id)
        except StorageError as error:  # the commit has landed; what is left is found next time
            log.warning("%s", error)
        return committed

    def read_manifest(self, scene_id: str) -> SceneManifest | None:
        """The committed manifest of a scene, or None if the scene was never committed.

        Raises:
            ArtifactCorrupted: a manifest is there but is not one (truncated, edited by hand).
        """
        key = self.scene_key(scene_id, MANIFEST_NAME)
        try:
            data = self.get_bytes(key)
        except ArtifactNotFound:
            return None
        manifest = _parse_manifest(data)
        if manifest is None:
            raise ArtifactCorrupted(f"{self.uri(key)} is not a readable scene manifest: rerun the scene to replace it")
        return manifest

    def committed_scenes(self) -> builtins.list[str]:  # the class has a method named list
        """Scene ids that have a committed manifest."""
        return sorted(
            key.split("/")[1] for key in self.list("scenes") if key.endswith(f"/{MANIFEST_NAME}") and key.count("/") == 2
        )

    def remove_version(self, scene_id: str, version: str) -> None:
        """Delete one version folder of a scene (a commit that failed, or one that was replaced)."""
        self._remove_tree(self.version_prefix(scene_id, version))

    def collect_garbage(self, scene_id: str, older_than_s: float = ORPHAN_AGE_S) -> builtins.list[str]:
        """Remove the scene's version folders that its manifest does not name and that are older
        than ``older_than_s``, and (locally) temporary files as old; returns the versions removed.

        Younger unnamed versions are left alone: they may be commits still writing their files.
        """
        try:
            current = self.read_manifest(scene_id)
        except ArtifactCorrupted:
            current = None
        keep = current.version if current is not None else None
        base = self.path(self.scene_key(scene_id, VERSIONS_DIR))
        try:
            entries = self.fs.ls(base, detail=False)
        except FileNotFoundError:
            entries = []
        except _TRANSIENT as error:
            raise StorageError(f"cannot list {self.uri(self.scene_key(scene_id, VERSIONS_DIR))}: {error}") from error
        now = time.time()
        removed = []
        for entry in entries:
            version = entry.rstrip("/").rsplit("/", 1)[-1]
            made = _version_time(version)
            if version == keep or made is None or now - made < older_than_s:
                continue
            self.remove_version(scene_id, version)
            removed.append(version)
        self.remove_stale_partials(self.scene_prefix(scene_id), older_than_s)
        return removed

    def remove_stale_partials(self, prefix: str, older_than_s: float = ORPHAN_AGE_S) -> int:
        """Remove the temporary files of local writes below ``prefix`` that no writer will finish
        (their process on this host is gone, or they are older than ``older_than_s``); returns
        how many. Only local stores write them; elsewhere this does nothing."""
        if not self._local:
            return 0
        removed = 0
        now = time.time()
        for folder, _, names in os.walk(self.path(prefix)):
            for name in names:
                path = os.path.join(folder, name)
                with _suppress_os_error():
                    if name.endswith(".partial") and (
                        _writer_is_gone(name) or now - os.path.getmtime(path) >= older_than_s
                    ):
                        os.remove(path)
                        removed += 1
        return removed

    # ------------------------------------------------------------------ manifest install
    def _install(
        self, key: str, data: bytes, scene_id: str, replace_if: Callable[[SceneManifest | None], bool] | None
    ) -> tuple[SceneManifest | None, ArtifactRef | None]:
        """Compare-and-swap of a manifest: returns the manifest it replaced and the new reference
        (None when ``replace_if`` refused)."""
        protocol = fsspec.core.split_protocol(self.url)[0]
        if self._local or protocol == "memory":
            with self._scene_lock(scene_id):
                try:
                    existing = _parse_manifest(self.get_bytes(key))
                except ArtifactNotFound:
                    existing = None
                if replace_if is not None and not replace_if(existing):
                    return existing, None
                return existing, self.put_bytes(key, data, "application/json")
        conditional = protocol in ("s3", "s3a")
        for _ in range(_INSTALL_ATTEMPTS):
            etag, current = self._read_with_etag(key)
            existing = None if current is None else _parse_manifest(current)
            if replace_if is not None and not replace_if(existing):
                return existing, None
            if not conditional:
                # No compare-and-swap here: the last install wins, and it names only its own files.
                return existing, self.put_bytes(key, data, "application/json")
            condition = {"IfNoneMatch": "*"} if etag is None else {"IfMatch": etag}
            try:
                self.fs.pipe_file(self.path(key), data, **condition)
            except PermissionError:
                raise
            except Exception as error:  # noqa: BLE001 - s3fs translates some 412s, lets others through
                if _precondition_failed(error):
                    time.sleep(0.01 + 0.05 * np.random.default_rng().random())  # another commit won; look again
                    continue
                if isinstance(error, _TRANSIENT):
                    raise StorageError(f"cannot write {self.uri(key)}: {error}") from error
                raise
            return existing, ArtifactRef(key=key, sha256=sha256_bytes(data), media_type="application/json", size=len(data))
        raise StorageError(f"{self.uri(key)} kept changing under {_INSTALL_ATTEMPTS} commits in a row; rerun the scene")

    def _read_with_etag(self, key: str) -> tuple[str | None, bytes | None]:
        """The object's ETag, then its bytes. Read in that order, a condition on the ETag can only
        fail if the bytes are newer than it, never pass for bytes it does not describe."""
        path = self.path(key)
        try:
            etag = self.fs.info(path).get("ETag")
            return etag, self.fs.cat_file(path)
        except FileNotFoundError:
            return None, None
        except _TRANSIENT as error:
            raise StorageError(f"cannot read {self.uri(key)}: {error}") from error

    @contextmanager
    def _scene_lock(self, scene_id: str) -> Iterator[None]:
        """Exclusive install of one scene's manifest: ``flock`` on a lock file beside it (released
        by the kernel if the holder dies, so there is no stale lock), or a lock in this process
        for ``memory://``."""
        if not self._local or fcntl is None:  # no flock (Windows): exact between threads, last-wins between processes
            with _memory_locks_guard:
                lock = _memory_locks.setdefault(f"{self.url}/{scene_id}", threading.Lock())
            with lock:
                yield
            return
        path = f"{self.path(self.scene_prefix(scene_id))}/{LOCK_NAME}"  # a dot name is no store key
        os.makedirs(os.path.dirname(path), exist_ok=True)
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX)
            yield
        finally:
            os.close(descriptor)  # closing releases the lock

    def _remove_replaced(self, old: SceneManifest | None, new: SceneManifest) -> None:
        """Delete what the manifest just replaced named, inside the scene's folder only."""
        if old is None or (old.version is not None and old.version == new.version):
            return
        try:
            if old.version is not None:
                self.remove_version(old.scene_id, old.version)
                return
            # A manifest from before versioned commits named files directly in the scene folder;
            # those, and stale object meshes of earlier runs beside them, are no longer anyone's.
            prefix = self.scene_prefix(old.scene_id) + "/"
            keep = {ref.key for ref in new.files.values()}
            for key in self.list(self.scene_prefix(old.scene_id)):
                relative = key[len(prefix) :]
                if relative != MANIFEST_NAME and not relative.startswith(f"{VERSIONS_DIR}/") and key not in keep:
                    self.delete(key)
        except StorageError as error:  # the new manifest stands; a leftover is only disk space
            log.warning("could not remove files replaced by the new manifest of %s: %s", new.scene_id, error)

    def _remove_tree(self, key: str) -> None:
        path = self.path(key)
        try:
            self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass
        except _TRANSIENT as error:
            raise StorageError(f"cannot delete {self.uri(key)}: {error}") from error


def _parse_manifest(data: bytes) -> SceneManifest | None:
    try:
        return SceneManifest.model_validate_json(data)
    except ValueError:  # pydantic's ValidationError is a ValueError
        return None


def _version_time(version: str) -> float | None:
    try:
        return datetime.strptime(version.split("-", 1)[0], "%Y%m%dT%H%M%S%fZ").replace(tzinfo=timezone.utc).timestamp()
    except ValueError:
        return None  # not a version this store made: never removed


def _writer_is_gone(partial_name: str) -> bool:
    """True when a ``.partial`` file's writer was a process of this host that no longer runs."""
    parts = partial_name.rsplit(".", 2)
    if len(parts) != 3:
        return False
    pid, _, host = parts[1].partition("@")
    if host != _HOST or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except OSError:  # it runs, as another user
        return False
    return False


@contextmanager
def _suppress_os_error() -> Iterator[None]:
    try:
        yield
    except OSError:
        pass
