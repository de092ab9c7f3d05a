"""Open-format encoders and decoders for the artifact store. Never pickle."""

from __future__ import annotations

import io
import json
from typing import TYPE_CHECKING, Any

import numpy as np

from scenecomplete.errors import InputError

if TYPE_CHECKING:
    import trimesh

MEDIA_TYPES = {
    ".png": "image/png",
    ".npy": "application/x-npy",
    ".npz": "application/x-npz",
    ".ply": "model/ply",
    ".glb": "model/gltf-binary",
    ".json": "application/json",
    ".md": "text/markdown",
    ".txt": "text/plain",
}


def media_type_for(key: str) -> str:
    for suffix, media_type in MEDIA_TYPES.items():
        if key.endswith(suffix):
            return media_type
    raise ValueError(f"no open format is registered for {key!r} (allowed: {', '.join(MEDIA_TYPES)})")


def encode_png(image: np.ndarray) -> bytes:
    """PNG of a ``(H, W)`` bool/uint8/uint16 image or an ``(H, W, 3)`` uint8 RGB image."""
    import cv2

    array = np.asarray(image)
    if array.dtype == bool:
        array = array.astype(np.uint8) * 255
    if array.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG holds uint8 or uint16 images, got {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 3:
        array = array[:, :, ::-1]  # OpenCV writes BGR
    elif array.ndim != 2:
        raise ValueError(f"PNG image must be (H, W) or (H, W, 3), got shape {array.shape}")
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(array))
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buffer.tobytes()


def decode_png(data: bytes, source: str = "<bytes>") -> np.ndarray:
    """Inverse of :func:`encode_png` (colour images come back RGB; dtype preserved)."""
    import cv2

    array = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise InputError(source, "not a readable image")
    if array.ndim == 3:
        if array.shape[2] == 4:
            array = array[:, :, :3]
        array = np.ascontiguousarray(array[:, :, ::-1])
    return array


def encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


def decode_npy(data: bytes, source: str = "<bytes>") -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as error:
        raise InputError(source, f"not a plain NPY array ({error})") from error


def encode_ply(mesh: "trimesh.Trimesh") -> bytes:
    return mesh.export(file_type="ply", encoding="binary")  # type: ignore[return-value]  # PLY is bytes; typed as any format's


def decode_mesh(data: bytes, file_type: str, source: str = "<bytes>") -> "trimesh.Trimesh":
    """Load a single triangle mesh from PLY/STL/OBJ/GLB bytes (a scene is concatenated)."""
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, process=False)
    except Exception as error:  # trimesh raises many types for malformed files
        raise InputError(source, f"not a readable {file_type.upper()} mesh ({error})") from error
    if isinstance(loaded, trimesh.Scene):
        geometries = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geometries:
            raise InputError(source, "mesh file contains no triangle geometry")
        loaded = trimesh.util.concatenate(geometries)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(source, "mesh file contains no triangles")
    return loaded


def encode_json(document: Any) -> bytes:
    return json.dumps(document, indent=2, sort_keys=True, allow_nan=False).encode()


def decode_json(data: bytes, source: str = "<bytes>") -> Any:
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(source, f"not valid JSON ({error})") from error


def load_mesh_file(source: str) -> "trimesh.Trimesh":
    """Read a mesh from a local path or any fsspec URL."""
    import fsspec

    from scenecomplete.storage.s3 import storage_options

    suffix = source.rsplit(".", 1)[-1].lower() if "." in source else ""
    if suffix not in ("ply", "stl", "obj", "glb", "off"):
        raise InputError(source, f"unsupported mesh format {suffix!r} (use PLY, STL, OBJ, OFF or GLB)")
    try:
        with fsspec.open(source, "rb", **storage_options(source)) as handle:
            data = handle.read()
    except FileNotFoundError as error:
        raise InputError(source, "mesh file does not exist") from error
    return decode_mesh(data, suffix, source)
