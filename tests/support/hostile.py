"""A corpus of hostile frames in the upstream layout, built on demand and never committed.

Every case is one frame folder (``rgb.png``, ``depth.png``, ``cam_K.txt``) that is a plausible
tabletop frame except for one defect. :func:`build_corpus` writes them all under one root;
:data:`CASES` names each case and the file its error must name. The tests and
``scripts/hostile_corpus.py`` share this builder, so the script measures exactly what the tests
assert on.

Large images are written by :func:`write_blank_png` as a 1-bit greyscale PNG streamed through
zlib row block by row block, so a 30000x30000 image costs about 100 kB on disk and well under a
second to build, while a decoder that trusts its header still has to allocate gigabytes.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

WIDTH, HEIGHT = 160, 120
TABLE_MM = 900


def camera_matrix(fx: float = 150.0, fy: float = 150.0, cx: float = WIDTH / 2 - 0.5,
                  cy: float = HEIGHT / 2 - 0.5) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def tabletop(width: int = WIDTH, height: int = HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W, 3)`` uint8 RGB and ``(H, W)`` uint16 millimetres: a table and two boxes."""
    rgb = np.full((height, width, 3), 190, np.uint8)
    depth = np.full((height, width), TABLE_MM, np.uint16)
    # The table tilts away from the camera towards the top of the image, as in a real view.
    depth += (np.arange(height, 0, -1)[:, None] * 2).astype(np.uint16)
    for (u0, v0, u1, v1), colour in (((40, 50, 70, 80), (200, 40, 40)), ((95, 45, 125, 78), (40, 60, 200))):
        depth[v0:v1, u0:u1] = TABLE_MM - 80
        rgb[v0:v1, u0:u1] = colour
    return rgb, depth


def write_png(path: Path, image: np.ndarray) -> Path:
    """An ``(H, W)`` grey or ``(H, W, C)`` RGB(A) image, uint8 or uint16, as PNG (RGB order in)."""
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = image[:, :, [2, 1, 0, 3][: image.shape[2]]]
    if not cv2.imwrite(str(path), np.ascontiguousarray(image)):
        raise OSError(f"could not write {path}")
    return path


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_blank_png(path: Path, width: int, height: int, *, claim_only: bool = False) -> Path:
    """A black 1-bit greyscale PNG of ``width`` x ``height``, streamed (cheap for any size).

    With ``claim_only`` the header claims that size but the image data stops after one row:
    a file of a few hundred bytes that says it is enormous.
    """
    row = b"\x00" * (1 + (width + 7) // 8)  # filter byte, then packed bits
    compressor = zlib.compressobj(9)
    rows_per_block = max(1, (1 << 22) // len(row))
    with open(path, "wb") as handle:
        handle.write(b"\x89PNG\r\n\x1a\n")
        handle.write(_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)))
        remaining = 1 if claim_only else height
        while remaining:
            count = min(remaining, rows_per_block)
            data = compressor.compress(row * count)
            if data:
                handle.write(_chunk(b"IDAT", data))
            remaining -= count
        handle.write(_chunk(b"IDAT", compressor.flush()))
        handle.write(_chunk(b"IEND", b""))
    return path


def write_frame(folder: Path, rgb: np.ndarray | None = None, depth_mm: np.ndarray | None = None,
                K: np.ndarray | None = None) -> Path:
    """One upstream frame folder; omitted parts come from :func:`tabletop` and :func:`camera_matrix`."""
    folder.mkdir(parents=True, exist_ok=True)
    good_rgb, good_depth = tabletop()
    write_png(folder / "rgb.png", good_rgb if rgb is None else rgb)
    write_png(folder / "depth.png", good_depth if depth_mm is None else depth_mm)
    np.savetxt(folder / "cam_K.txt", camera_matrix() if K is None else K)
    return folder


def write_large_frame(folder: Path, width: int, height: int) -> Path:
    """The control frame scaled to ``width`` x ``height`` (the camera scaled with it): a valid
    frame as large as the pixel cap allows, to measure what the largest accepted input costs."""
    rgb, depth = tabletop()
    scale = width / WIDTH
    rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_NEAREST)
    depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    K = camera_matrix(150.0 * scale, 150.0 * height / HEIGHT, width / 2 - 0.5, height / 2 - 0.5)
    return write_frame(folder, rgb, depth, K)


def _replace(folder: Path, name: str, make: Callable[[Path], object]) -> None:
    target = folder / name
    target.unlink()
    make(target)


def _all_depth(value: int) -> Callable[[Path], Path]:
    return lambda folder: write_frame(folder, depth_mm=np.full((HEIGHT, WIDTH), value, np.uint16))


def _depth_in_metres(folder: Path) -> Path:
    _, depth = tabletop()
    return write_frame(folder, depth_mm=np.round(depth / 1000.0).astype(np.uint16))  # 0 or 1


def _with_file(name: str, make: Callable[[Path], object]) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        write_frame(folder)
        _replace(folder, name, make)
        return folder

    return build


def _truncated(path: Path) -> None:
    _, depth = tabletop()
    write_png(path, depth)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _wrong_channels(path: Path) -> None:
    write_png(path, np.repeat(tabletop()[1][:, :, None], 3, axis=2))


def _sixteen_bit_colour(path: Path) -> None:
    write_png(path, tabletop()[0].astype(np.uint16) * 257)


def _smaller_depth(path: Path) -> None:
    write_png(path, tabletop(WIDTH // 2, HEIGHT // 2)[1])


def _random_bytes(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())


# name -> (builder of the frame folder, the file the error must name). A builder takes the
# folder to create and returns it.
CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    "depth_all_65535": (_all_depth(65535), "depth.png"),
    "depth_all_zero": (_all_depth(0), "depth.png"),
    "depth_in_metres": (_depth_in_metres, "depth.png"),
    "fx_0.001": (lambda f: write_frame(f, K=camera_matrix(fx=0.001)), "cam_K.txt"),
    "fx_1e9": (lambda f: write_frame(f, K=camera_matrix(fx=1e9, fy=1e9)), "cam_K.txt"),
    "principal_point_outside": (lambda f: write_frame(f, K=camera_matrix(cx=1.5 * WIDTH)), "cam_K.txt"),
    "rgb_30000x30000": (_with_file("rgb.png", lambda p: write_blank_png(p, 30000, 30000)), "rgb.png"),
    "depth_header_60000x60000": (
        _with_file("depth.png", lambda p: write_blank_png(p, 60000, 60000, claim_only=True)), "depth.png"),
    "depth_truncated": (_with_file("depth.png", _truncated), "depth.png"),
    "depth_empty": (_with_file("depth.png", lambda p: p.write_bytes(b"")), "depth.png"),
    "depth_random_bytes": (_with_file("depth.png", _random_bytes), "depth.png"),
    "depth_three_channels": (_with_file("depth.png", _wrong_channels), "depth.png"),
    "rgb_16_bit": (_with_file("rgb.png", _sixteen_bit_colour), "rgb.png"),
    "depth_smaller_than_rgb": (_with_file("depth.png", _smaller_depth), "depth.png"),
    "depth_is_a_fifo": (_with_file("depth.png", os.mkfifo), "depth.png"),
    "depth_is_a_directory": (_with_file("depth.png", lambda p: p.mkdir()), "depth.png"),
    "depth_is_dev_zero": (_with_file("depth.png", lambda p: p.symlink_to("/dev/zero")), "depth.png"),
    "depth_missing": (_with_file("depth.png", lambda p: None), "depth.png"),
    # Console markup in a file must reach the user as text, not as styling or a markup error.
    "cam_K_with_markup": (_with_file("cam_K.txt", lambda p: p.write_text("[/red] [[fx, s, cx]\n")), "cam_K.txt"),
}


def build_case(root: Path, name: str) -> Path:
    """Write case ``name`` as the frame folder ``root/name`` and return it."""
    build, _ = CASES[name]
    return build(root / name)


def build_corpus(root: Path) -> dict[str, Path]:
    """Every case of :data:`CASES` under ``root``, one folder each, by name."""
    return {name: build_case(root, name) for name in CASES}
