"""Checks on a committed scene that fault tests share: does its manifest tell the truth?"""

from __future__ import annotations

import hashlib
import os

from scenecomplete.model import SceneManifest
from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.store import MANIFEST_NAME


def assert_consistent(store: ArtifactStore, scene_id: str) -> SceneManifest:
    """The scene's manifest exists, every file it names is stored with the recorded hash and
    size, all inside its own version folder, and poses.json points at exactly its meshes."""
    manifest = store.read_manifest(scene_id)
    assert manifest is not None, f"{scene_id} has no manifest"
    own = f"{store.version_prefix(scene_id, manifest.version)}/" if manifest.version else None
    for role, ref in manifest.files.items():
        data = store.fs.cat_file(store.path(ref.key))
        assert hashlib.sha256(data).hexdigest() == ref.sha256, f"{role}={ref.key} does not match its hash"
        assert len(data) == ref.size, f"{role}={ref.key} has {len(data)} bytes, recorded {ref.size}"
        if own is not None:
            assert ref.key.startswith(own), f"{role}={ref.key} is outside version {manifest.version}"
    if "poses" in manifest.files:
        poses = store.get_json(manifest.files["poses"])
        meshes = {ref.key for role, ref in manifest.files.items() if role.startswith("mesh/")}
        assert {entry["mesh"] for entry in poses["objects"]} == meshes
    return manifest


def stray_files(store: ArtifactStore, scene_id: str) -> set[str]:
    """Keys in the scene's folder that its manifest does not name (hidden files included)."""
    manifest = store.read_manifest(scene_id)
    named = {ref.key for ref in manifest.files.values()} if manifest is not None else set()
    prefix = store.scene_prefix(scene_id)
    base = store.path(prefix)
    try:
        found = store.fs.find(base)
    except FileNotFoundError:
        found = []
    keys = {path[len(store.root) + 1 :] if path.startswith(store.root + "/") else path.lstrip("/") for path in found}
    return {key for key in keys if key not in named and key != f"{prefix}/{MANIFEST_NAME}" and not key.endswith("/.manifest.lock")}


def partial_files(root: str) -> list[str]:
    """Temporary files left anywhere below a local directory."""
    return [os.path.join(folder, name) for folder, _, names in os.walk(root) for name in names if name.endswith(".partial")]


_KILLED_WRITER = """
import os, signal, sys
from scenecomplete.storage import ArtifactStore
os.replace = lambda source, target: os.kill(os.getpid(), signal.SIGKILL)  # killed before the rename
ArtifactStore(sys.argv[1]).put_bytes(sys.argv[2], b"written by a process that was killed")
"""


def killed_write(store_url: str, key: str) -> None:
    """Write ``key`` in a child process that is killed with SIGKILL before its rename, as a
    kill -9 in the middle of a local write leaves its temporary file."""
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    child = subprocess.run([sys.executable, "-c", _KILLED_WRITER, store_url, key], cwd=repo, capture_output=True)
    assert child.returncode == -9, child.stderr.decode()
