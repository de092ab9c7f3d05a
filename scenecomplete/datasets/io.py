"""Reading the files of a dataset, with errors that name the file and the problem.

Every read is bounded before it allocates: a file must be a regular file (a FIFO would block
forever, a device never end) no larger than ``max_file_bytes``, and an image's header must
claim no more than ``max_pixels`` before it is decoded (see :mod:`scenecomplete.datasets.limits`).
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np

from scenecomplete.datasets.limits import DEFAULT_LIMITS, FrameLimits, check_camera, check_depth_units, check_pixels
from scenecomplete.errors import InputError, LimitExceeded
from scenecomplete.storage.objects import is_s3_filesystem, read_object
from scenecomplete.storage.s3 import url_to_fs

if TYPE_CHECKING:
    from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame

_SPECIAL_FILES = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_regular(url: str, mode: int, size: int, max_bytes: int) -> None:
    if stat.S_ISDIR(mode):
        raise InputError(url, "is a directory, expected a file")
    for test, kind in _SPECIAL_FILES:
        if test(mode):
            raise InputError(url, f"is {kind}, not a regular file: refused, reading it could block or never end")
    if size > max_bytes:
        raise LimitExceeded(
            url,
            f"file is {size:,} bytes, over the limit of {max_bytes:,} bytes (ingest.limits.max_file_bytes)",
        )


def read_file_bytes(url: str, max_bytes: int = DEFAULT_LIMITS.max_file_bytes) -> bytes:
    """The contents of a regular file of at most ``max_bytes`` bytes.

    A local path is checked by ``stat`` before it is opened, and again on the open descriptor
    (opened non-blocking, so a FIFO swapped in between cannot block either).
    """
    from fsspec.implementations.local import LocalFileSystem

    fs, path = url_to_fs(url)
    if isinstance(fs, LocalFileSystem):
        return _read_local(url, path, max_bytes)
    try:
        info = fs.info(path)
    except FileNotFoundError as error:
        raise InputError(url, "file does not exist") from error
    if info.get("type") == "directory":
        raise InputError(url, "is a directory, expected a file")
    _check_regular(url, stat.S_IFREG, int(info.get("size") or 0), max_bytes)
    try:
        if is_s3_filesystem(fs):  # the version the size was checked on, even when read in ranges
            data = read_object(fs, path, info=info)
        else:
            with fs.open(path, "rb") as handle:
                data = handle.read(max_bytes + 1)
    except FileNotFoundError as error:
        raise InputError(url, "file does not exist") from error
    except IsADirectoryError as error:
        raise InputError(url, "is a directory, expected a file") from error
    _check_regular(url, stat.S_IFREG, len(data), max_bytes)
    return data


def _read_local(url: str, path: str, max_bytes: int) -> bytes:
    try:
        before = os.stat(path)
    except FileNotFoundError as error:
        raise InputError(url, "file does not exist") from error
    except OSError as error:
        raise InputError(url, f"cannot be read ({error.strerror or error})") from error
    _check_regular(url, before.st_mode, before.st_size, max_bytes)
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as error:
        raise InputError(url, "file does not exist") from error
    except OSError as error:
        raise InputError(url, f"cannot be read ({error.strerror or error})") from error
    with os.fdopen(descriptor, "rb") as handle:
        after = os.fstat(handle.fileno())
        _check_regular(url, after.st_mode, after.st_size, max_bytes)
        try:
            data = handle.read(max_bytes + 1)
        except OSError as error:
            raise InputError(url, f"cannot be read ({error.strerror or error})") from error
    _check_regular(url, stat.S_IFREG, len(data), max_bytes)
    return data


def image_size(data: bytes, url: str) -> tuple[int, int]:
    """``(width, height)`` from an image file's header, without decoding its pixels."""
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise InputError(url, "not a readable image: the file is empty (0 bytes)")
    if data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR" and len(data) >= 24:
        # Read directly, so an enormous PNG is reported with its size, not as PIL's bomb error.
        return struct.unpack(">II", data[16:24])
    # PIL's own decompression-bomb guard (Image.MAX_IMAGE_PIXELS) is left as it is: it warns
    # above it and raises above twice it. The warning is silenced because max_pixels, which may
    # not exceed PIL's limit, is checked right after from the same header; the error is a
    # header past twice PIL's limit, so over max_pixels too.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(io.BytesIO(data)) as image:
                return image.size
        except Image.DecompressionBombError as error:
            raise LimitExceeded(
                url, f"image header claims more than {2 * (Image.MAX_IMAGE_PIXELS or 0) / 1e6:.0f} megapixels, over the "
                "limit (ingest.limits.max_pixels)"
            ) from error
        except UnidentifiedImageError as error:
            raise InputError(url, "not a readable image: no known image format in its header") from error
        except (OSError, SyntaxError, ValueError, struct.error) as error:
            raise InputError(url, f"not a readable image: its header is corrupt ({error})") from error


def decode_image(url: str, limits: FrameLimits = DEFAULT_LIMITS) -> np.ndarray:
    """An image file decoded as it is stored (dtype and channels kept, colour in BGR order).

    The file is refused from its size and its header before any pixel is decoded.
    """
    import cv2

    data = read_file_bytes(url, limits.max_file_bytes)
    width, height = image_size(data, url)
    check_pixels(width, height, url, limits)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(url, f"not a readable image: its {width}x{height} pixel data is truncated or corrupt")
    return image


def read_rgb(url: str, limits: FrameLimits = DEFAULT_LIMITS) -> np.ndarray:
    """An 8-bit colour image as ``(H, W, 3)`` uint8 RGB (grey is expanded, alpha dropped)."""
    image = decode_image(url, limits)
    if image.dtype != np.uint8:
        raise InputError(url, f"colour image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        raise InputError(url, f"colour image must have 3 channels, got {image.shape[2]}")
    return np.ascontiguousarray(image[:, :, ::-1])


def read_depth(url: str, metres_per_unit: float, limits: FrameLimits = DEFAULT_LIMITS) -> np.ndarray:
    """A 16-bit depth PNG as float32 metres; 0 stays 0 (no return)."""
    if not np.isfinite(metres_per_unit) or metres_per_unit <= 0:
        raise InputError(url, f"depth scale must be positive, got {metres_per_unit}")
    image = decode_image(url, limits)
    if image.ndim != 2:
        raise InputError(url, f"depth image must be single-channel, got shape {image.shape}")
    if image.dtype != np.uint16:
        raise InputError(url, f"depth image must be 16-bit (uint16), got {image.dtype}")
    return (image.astype(np.float32) * np.float32(metres_per_unit)).astype(np.float32)


def read_label_image(url: str, limits: FrameLimits = DEFAULT_LIMITS) -> np.ndarray:
    """A single-channel integer label or mask image (uint8 or uint16)."""
    image = decode_image(url, limits)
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


# ---------------------------------------------------------------------------------------------
# Shared by the readers and the BOP writer: URL joins, listings, atomic writes, frame assembly.


def join_url(base: str, *parts: str) -> str:
    """``base/part/...`` for a local path or an fsspec URL (no normalisation of ``..``)."""
    return "/".join([base.rstrip("/"), *(part.strip("/") for part in parts)])


def list_children(fs: Any, path: str) -> list[tuple[str, bool]]:
    """``(name, is_directory)`` of the entries directly under ``path``, sorted by name.

    Hidden entries (a leading ``.``, e.g. ``.ipynb_checkpoints`` or a writer's temporary file)
    are left out; a missing folder lists as empty. Reads no file contents.
    """
    try:
        entries = fs.ls(path, detail=True)
    except (FileNotFoundError, NotADirectoryError):
        return []
    children = []
    for entry in entries:
        name = str(entry["name"]).rstrip("/").rsplit("/", 1)[-1]
        if not name or name.startswith("."):
            continue
        children.append((name, entry.get("type") == "directory"))
    return sorted(children)


def write_bytes_atomic(url: str, data: bytes) -> None:
    """Write ``data`` to ``url`` so that a reader never sees a partial file.

    Locally: a hidden temporary file in the same folder, renamed into place (rename is atomic
    within one filesystem). On object stores a single PUT is already all-or-nothing.
    """
    import os
    import uuid

    from fsspec.implementations.local import LocalFileSystem

    fs, path = url_to_fs(url)
    if isinstance(fs, LocalFileSystem):
        directory, name = os.path.split(path)
        os.makedirs(directory or ".", exist_ok=True)
        temporary = os.path.join(directory, f".{name}.{uuid.uuid4().hex}.partial")
        try:
            with open(temporary, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, path)
        finally:
            if os.path.exists(temporary):
                os.remove(temporary)
    else:
        parent = path.rsplit("/", 1)[0]
        if parent:
            fs.makedirs(parent, exist_ok=True)
        fs.pipe_file(path, data)


def make_pose(rotation: Any, translation_m: Any, source: str, what: str) -> "Pose":
    """A :class:`Pose` from a rotation and a translation in metres, failing against ``source``.

    Args:
        rotation: 9 numbers (row-major) or a ``(3, 3)`` array.
        translation_m: 3 numbers, metres.
        source: the file the numbers came from.
        what: which entry of the file, e.g. ``"image 3, object 0"``.
    """
    from pydantic import ValidationError

    from scenecomplete.model import Pose

    try:
        R = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation_m, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(source, f"{what}: pose values are not numbers ({error})") from error
    if R.size != 9 or t.size != 3:
        raise InputError(source, f"{what}: expected a 3x3 rotation and 3 translation values, got {R.size} and {t.size}")
    R = R.reshape(3, 3)
    if np.all(np.isfinite(R)):
        # Annotations are stored with a few decimals (BOP) or as float32 (GraspNet), so a
        # rotation may miss orthonormality by rounding; snap it to the nearest rotation, but
        # only when it is close: a far-off matrix is a wrong file, not rounding.
        u, _, vt = np.linalg.svd(R)
        nearest = u @ vt
        if np.linalg.det(nearest) > 0 and np.abs(nearest - R).max() < 1e-3:
            R = nearest
    try:
        return Pose.from_rotation_translation(R, t.reshape(3))
    except (ValidationError, ValueError) as error:
        reasons = "; ".join(e["msg"] for e in error.errors()) if isinstance(error, ValidationError) else str(error)
        raise InputError(source, f"{what}: invalid pose ({reasons})") from error


def check_image_size(image: np.ndarray, expected_hw: tuple[int, int], url: str, reference_url: str) -> None:
    """Fail against ``url`` when ``image`` is not ``expected_hw`` = (H, W) of ``reference_url``."""
    if tuple(image.shape[:2]) != tuple(expected_hw):
        raise InputError(
            url,
            f"image size {image.shape[1]}x{image.shape[0]} does not match {reference_url} "
            f"({expected_hw[1]}x{expected_hw[0]})",
        )


def build_frame(
    scene_id: str,
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    *,
    rgb_url: str,
    depth_url: str,
    camera_url: str,
    source: str,
    limits: FrameLimits = DEFAULT_LIMITS,
) -> "RGBDFrame":
    """An :class:`RGBDFrame` from decoded arrays, each problem reported against its own file.

    Args:
        scene_id: the frame's id (checked).
        rgb: ``(H, W, 3)`` uint8.
        depth_m: ``(H, W)`` float32 metres, 0 where the sensor returned nothing.
        K: ``(3, 3)`` intrinsic matrix in pixels.
        rgb_url, depth_url, camera_url: the files the arrays came from, for messages.
        source: what the frame as a whole came from (recorded on the frame).
        limits: the plausibility bounds of the camera and the depth units (with their overrides).
    """
    from scenecomplete.model import RGBDFrame
    from scenecomplete.validation import check_scene_id

    check_scene_id(scene_id, source)
    check_image_size(depth_m, rgb.shape[:2], depth_url, rgb_url)
    if not np.any(np.isfinite(depth_m) & (depth_m > 0)):
        raise InputError(depth_url, "depth is zero or NaN everywhere: no valid measurement")
    check_depth_units(depth_m, depth_url, limits)
    intrinsics = make_intrinsics(K, width=rgb.shape[1], height=rgb.shape[0], source=camera_url)
    check_camera(K, rgb.shape[1], rgb.shape[0], camera_url, limits)
    return RGBDFrame(scene_id=scene_id, rgb=rgb, depth=depth_m, intrinsics=intrinsics, source=source)
