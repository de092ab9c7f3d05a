"""Ground-truth object models, read from wherever a dataset keeps them (any fsspec URL).

A :class:`~scenecomplete.model.GroundTruthObject` only names its model (``mesh_source``, in
the model file's units); reading it is I/O, so it happens here, at the datasets' boundary, and
not in the data model. A model is decoded once per file version (size and modification time)
and shared between the objects and frames that use it; each caller gets its own copy.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

from scenecomplete.model import GroundTruthObject
from scenecomplete.storage.codecs import load_mesh_file
from scenecomplete.storage.s3 import url_to_fs

if TYPE_CHECKING:
    import trimesh


def object_mesh(obj: GroundTruthObject) -> "trimesh.Trimesh":
    """The object's model in its object frame, in metres."""
    return _load_cached(obj.mesh_source, float(obj.mesh_unit_scale), _file_version(obj.mesh_source)).copy()


def object_mesh_in_camera(obj: GroundTruthObject) -> "trimesh.Trimesh":
    """The object's model placed in the camera frame by its pose, in metres."""
    mesh = object_mesh(obj)
    mesh.apply_transform(obj.pose.as_matrix())
    return mesh


@functools.lru_cache(maxsize=256)
def _load_cached(source: str, unit_scale: float, version: str) -> "trimesh.Trimesh":
    mesh = load_mesh_file(source)
    if unit_scale != 1.0:
        mesh.apply_scale(unit_scale)
    return mesh


def _file_version(source: str) -> str:
    """Size and modification time, so a file rewritten at the same path is read again."""
    try:
        fs, path = url_to_fs(source)
        info = fs.info(path)
    except (OSError, ValueError):
        return ""  # the loader reports a missing file with its own message
    return f"{info.get('size')}:{info.get('mtime', info.get('created', ''))}"
