"""Reading the files of a dataset, with errors that name the file and the problem."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import fsspec
import numpy as np

from scenecomplete.errors import InputError

if TYPE_CHECKING:
    from scenecomplete.model import CameraIntrinsics


def read_file_bytes(url: str) -> bytes:
    try:
        with fsspec.open(url, "rb") as handle:
            return handle.read()
    except FileNotFoundError as error:
        raise InputError(url, "file does not exist") from error
    except IsADirectoryError as error:
        raise InputError(url, "is a directory, expected a file") from error


def read_rgb(url: str) -> np.ndarray:
    """An 8-bit colour image as ``(H, W, 3)`` uint8 RGB (grey is expanded, alpha dropped)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(read_file_bytes(url), np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(url, "not a readable image")
    if image.dtype != np.uint8:
        raise InputError(url, f"colour image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        raise InputError(url, f"colour image must have 3 channels, got {image.shape[2]}")
    return np.ascontiguousarray(image[:, :, ::-1])


def read_depth(url: str, metres_per_unit: float) -> np.ndarray:
    """A 16-bit depth PNG as float32 metres; 0 stays 0 (no return)."""
    import cv2

    if not np.isfinite(metres_per_unit) or metres_per_unit <= 0:
        raise InputError(url, f"depth scale must be positive, got {metres_per_unit}")
    image = cv2.imdecode(np.frombuffer(read_file_bytes(url), np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(url, "not a readable image")
    if image.ndim != 2:
        raise InputError(url, f"depth image must be single-channel, got shape {image.shape}")
    if image.dtype != np.uint16:
        raise InputError(url, f"depth image must be 16-bit (uint16), got {image.dtype}")
    return (image.astype(np.float32) * np.float32(metres_per_unit)).astype(np.float32)


def read_label_image(url: str) -> np.ndarray:
    """A single-channel integer label or mask image (uint8 or uint16)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(read_file_bytes(url), np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(url, "not a readable image")
    if image.ndim != 2:
        raise InputError(url, f"label image must be single-channel, got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(url, f"label image must be 8- or 16-bit, got {image.dtype}")
    return image


def read_json(url: str) -> Any:
    data = read_file_bytes(url)
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(url, f"not valid JSON ({error})") from error


def read_matrix_text(url: str, shape: tuple[int, ...]) -> np.ndarray:
    """A whitespace-separated text matrix such as ``cam_K.txt``."""
    text = read_file_bytes(url).decode("utf-8", errors="replace")
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError as error:
        raise InputError(url, f"expected numbers only ({error})") from error
    if values.size != int(np.prod(shape)):
        raise InputError(url, f"expected {int(np.prod(shape))} numbers for a {shape} matrix, found {values.size}")
    if not np.all(np.isfinite(values)):
        raise InputError(url, "matrix contains NaN or infinity")
    return values.reshape(shape)


def make_intrinsics(K: np.ndarray, width: int, height: int, source: str) -> "CameraIntrinsics":
    """Intrinsics from a 3x3 matrix, with a validation failure reported against ``source``."""
    from pydantic import ValidationError

    from scenecomplete.model import CameraIntrinsics

    try:
        return CameraIntrinsics.from_matrix(np.asarray(K, dtype=np.float64), width=width, height=height)
    except (ValidationError, ValueError) as error:
        reasons = "; ".join(e["msg"] for e in error.errors()) if isinstance(error, ValidationError) else str(error)
        raise InputError(source, f"invalid camera intrinsics: {reasons}") from error
