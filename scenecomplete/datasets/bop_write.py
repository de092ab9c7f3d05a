"""Writing the BOP format (:func:`write_bop_models`, :func:`write_bop_frame`): the benchmark
generator stores its renders as a BOP dataset, so one reader (:class:`~scenecomplete.datasets.bop.BopReader`)
serves the synthetic benchmark and the real datasets alike. Layout and units: see
:mod:`scenecomplete.datasets.bop`.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from scenecomplete.datasets.bop_layout import (
    AMODAL_MASK_FOLDER,
    CAMERA_FILE,
    GT_FILE,
    GT_INFO_FILE,
    MODELS_INFO_FILE,
    VISIBLE_MASK_FOLDER,
    _is_int,
    _mask_file_name,
    _model_file_name,
)
from scenecomplete.datasets.io import join_url, list_children, read_json, write_bytes_atomic
from scenecomplete.errors import InputError
from scenecomplete.model import CameraIntrinsics, Pose
from scenecomplete.storage.s3 import url_to_fs
from scenecomplete.validation import check_scene_id

if TYPE_CHECKING:
    import trimesh


@dataclass
class BopObjectRecord:
    """One object instance in one frame, as :func:`write_bop_frame` stores it.

    Attributes:
        obj_id: the model's id (its file is ``models/obj_{obj_id:06d}.ply``); BOP counts from 1.
        pose: object-to-camera, metres.
        visible_mask: ``(H, W)`` bool, pixels where this object is the first surface; must lie
            within ``amodal_mask``.
        amodal_mask: ``(H, W)`` bool, the object's whole silhouette ignoring occluders.
    """

    obj_id: int
    pose: Pose
    visible_mask: np.ndarray
    amodal_mask: np.ndarray


def _encode_bop_json(document: dict[str, Any]) -> bytes:
    """One entry per line, ids in numeric order (as bop_toolkit writes them): diffable, and a
    reader can find an image's entry by eye."""

    def order(key: str) -> tuple[int, int | str]:
        return (0, int(key)) if key.isdigit() else (1, key)

    lines = [
        f"  {json.dumps(key)}: {json.dumps(document[key], allow_nan=False)}" for key in sorted(document, key=order)
    ]
    return ("{\n" + ",\n".join(lines) + "\n}\n").encode()


def _read_json_object(url: str) -> dict[str, Any]:
    """An existing JSON object to merge into, or an empty one where the file is not there yet."""
    fs, path = url_to_fs(url)
    if not fs.exists(path):
        return {}
    document = read_json(url)
    if not isinstance(document, dict):
        raise InputError(url, f"expected a JSON object keyed by id, got {type(document).__name__}")
    return document


def _check_obj_id(obj_id: Any) -> int:
    if not _is_int(obj_id) and not isinstance(obj_id, np.integer):
        raise ValueError(f"obj_id must be an integer, got {obj_id!r}")
    if not 0 <= int(obj_id) <= 999_999:
        raise ValueError(f"obj_id must be in 0..999999 (six digits in the file name), got {obj_id}")
    return int(obj_id)


def _diameter(vertices: np.ndarray) -> float:
    """The largest distance between two vertices (BOP's ``diameter``), same units as input."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import cdist

    points = np.asarray(vertices, dtype=np.float64)
    try:
        # The farthest pair is always among the hull's vertices, which are few.
        points = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):  # flat or degenerate model: compare all vertices
        pass
    chunk = max(1, 2**22 // max(1, len(points)))  # bounds the distance block to ~32 MB
    best = 0.0
    for start in range(0, len(points), chunk):
        best = max(best, float(cdist(points[start : start + chunk], points).max()))
    return best


def write_bop_models(root: str, models: dict[int, "trimesh.Trimesh"], names: dict[int, str] | None = None) -> None:
    """Write object models and ``models_info.json`` under ``root/models/``.

    Args:
        root: the dataset root, a local path or fsspec URL.
        models: object id -> mesh in its object frame, **metres**; stored as
            ``obj_{id:06d}.ply`` in millimetres, as BOP expects.
        names: optional object id -> human-readable name, stored as ``"name"`` in
            ``models_info.json`` (read back by :class:`BopReader`); only ids in ``models`` are used.

    ``models_info.json`` gets, per object, ``diameter`` and ``min_x/y/z``, ``size_x/y/z`` in
    millimetres; entries of other objects already in the file are kept. Every file is written
    whole or not at all (temporary file, then rename).
    """
    names = names or {}
    info_url = join_url(root, "models", MODELS_INFO_FILE)
    info = _read_json_object(info_url)
    for obj_id, mesh in sorted(models.items()):
        obj_id = _check_obj_id(obj_id)
        if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
            raise ValueError(f"model of object {obj_id} has no triangles")
        mesh_mm = mesh.copy()
        mesh_mm.apply_scale(1000.0)
        write_bytes_atomic(
            join_url(root, "models", _model_file_name(obj_id)),
            mesh_mm.export(file_type="ply", encoding="binary"),  # type: ignore[arg-type]  # PLY is bytes; typed as any format's
        )
        lower, upper = np.asarray(mesh_mm.bounds, dtype=np.float64)
        entry: dict[str, Any] = {"diameter": _diameter(mesh_mm.vertices)}
        for axis, (low, high) in zip("xyz", zip(lower, upper, strict=True), strict=True):
            entry[f"min_{axis}"] = float(low)
            entry[f"size_{axis}"] = float(high - low)
        if obj_id in names:
            entry["name"] = str(names[obj_id])
        info[str(obj_id)] = entry
    write_bytes_atomic(info_url, _encode_bop_json(info))


def _bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP box ``[x, y, w, h]`` of a mask; ``[-1, -1, -1, -1]`` when it is empty.

    Width is ``x_max - x_min`` without ``+1``: that is bop_toolkit's ``calc_2d_bbox``, and
    tools that read these files expect its numbers.
    """
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def encode_bop_depth(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """``(H, W)`` float metres -> uint16 BOP depth: ``round(depth_m * 1000 / depth_scale)``.

    Non-finite or non-positive depth (no return) is stored as 0; depth beyond the 16-bit range
    (65535 x depth_scale mm: 6.5 m at the default 0.1) is clipped to 65535.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    units = np.where(valid, depth, 0.0) * (1000.0 / depth_scale)
    return np.clip(np.rint(units), 0, 65535).astype(np.uint16)


def write_bop_frame(
    root: str,
    split: str,
    scene: int,
    im_id: int,
    rgb: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    objects: list[BopObjectRecord],
    depth_scale: float = 0.1,
    *,
    table_plane: np.ndarray | None = None,
) -> None:
    """Write one frame of a BOP scene and merge its entries into the scene's JSON files.

    Args:
        root: the dataset root, a local path or fsspec URL.
        split: split folder name, e.g. ``"test"`` (becomes part of scene ids).
        scene: scene number (folder ``{scene:06d}``).
        im_id: image number within the scene (files ``{im_id:06d}.png``).
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth_m: ``(H, W)`` depth in metres; 0, negative-free, NaN = no return.
        intrinsics: the camera of both images (size ``W x H``).
        objects: the annotated objects; the k-th becomes ``mask*/{im_id:06d}_{k:06d}.png``.
        depth_scale: millimetres per stored depth unit (0.1: 0.1 mm steps, up to 6.5 m).
        table_plane: optional ``(4,)`` plane ``n . x + d = 0`` in the camera frame, ``d`` in
            metres, normal pointing up; stored (``d`` in mm) as ``table_plane`` in
            ``scene_camera.json`` and read back as ``GroundTruth.table_plane``.

    Writes ``rgb/``, ``depth/`` (``round(depth_m * 1000 / depth_scale)``, see
    :func:`encode_bop_depth`), ``mask/`` and ``mask_visib/``, and this image's entries of
    ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json`` (``bbox_obj``,
    ``bbox_visib``, ``px_count_all``, ``px_count_valid``, ``px_count_visib``, ``visib_fract``),
    replacing any earlier entry of the same image.

    Each file is replaced atomically, and the RGB image, which makes the frame visible to
    :class:`BopReader`, is written last: a crash leaves no half-written JSON and no frame that
    lists but lacks its annotation. The JSON files are read, updated and rewritten, so the
    frames of one scene must be written by one writer at a time.
    """
    from scenecomplete.storage.codecs import encode_png

    check_scene_id(split, join_url(root, split))
    for label, number in (("scene", scene), ("im_id", im_id)):
        if not (_is_int(number) or isinstance(number, np.integer)) or not 0 <= int(number) <= 999_999:
            raise ValueError(f"{label} must be an integer in 0..999999, got {number!r}")
    scene, im_id = int(scene), int(im_id)
    rgb, depth_m = _checked_image(rgb, depth_m, intrinsics, depth_scale)
    if table_plane is not None:
        table_plane = np.asarray(table_plane, dtype=np.float64).reshape(-1)
        if table_plane.size != 4 or not np.all(np.isfinite(table_plane)) or np.linalg.norm(table_plane[:3]) < 1e-9:
            raise ValueError(f"table_plane must be 4 finite numbers with a non-zero normal, got {table_plane}")
    amodal_masks, visible_masks = _checked_masks(objects, depth_m.shape)

    scene_url = join_url(root, split, f"{scene:06d}")
    image = f"{im_id:06d}"
    depth_units = encode_bop_depth(depth_m, depth_scale)
    write_bytes_atomic(join_url(scene_url, "depth", f"{image}.png"), encode_png(depth_units))
    _remove_stale_masks(scene_url, im_id, len(objects))
    for index, (amodal, visible) in enumerate(zip(amodal_masks, visible_masks, strict=True)):
        write_bytes_atomic(join_url(scene_url, AMODAL_MASK_FOLDER, _mask_file_name(im_id, index)), encode_png(amodal))
        write_bytes_atomic(join_url(scene_url, VISIBLE_MASK_FOLDER, _mask_file_name(im_id, index)), encode_png(visible))

    camera_entry: dict[str, Any] = {"cam_K": intrinsics.matrix.reshape(-1).tolist(), "depth_scale": float(depth_scale)}
    if table_plane is not None:
        normal = table_plane[:3] / np.linalg.norm(table_plane[:3])
        offset_mm = table_plane[3] / np.linalg.norm(table_plane[:3]) * 1000.0
        camera_entry["table_plane"] = [*normal.tolist(), float(offset_mm)]
    gt_entries, info_entries = _annotations(objects, amodal_masks, visible_masks, depth_units > 0)
    for file_name, entry in ((GT_INFO_FILE, info_entries), (GT_FILE, gt_entries), (CAMERA_FILE, camera_entry)):
        url = join_url(scene_url, file_name)
        document = _read_json_object(url)
        document[str(im_id)] = entry
        write_bytes_atomic(url, _encode_bop_json(document))
    write_bytes_atomic(join_url(scene_url, "rgb", f"{image}.png"), encode_png(rgb))


def _checked_image(
    rgb: np.ndarray, depth_m: np.ndarray, intrinsics: CameraIntrinsics, depth_scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """The colour and depth images as arrays, checked against each other and the intrinsics."""
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_m.shape != rgb.shape[:2]:
        raise ValueError(f"depth shape {depth_m.shape} does not match the RGB image's {rgb.shape[:2]}")
    if np.any(depth_m < 0):
        raise ValueError("depth has negative values")
    if intrinsics.shape != depth_m.shape:
        raise ValueError(
            f"intrinsics are for a {intrinsics.width}x{intrinsics.height} image, got {rgb.shape[1]}x{rgb.shape[0]}"
        )
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    return rgb, depth_m


def _checked_masks(objects: list[BopObjectRecord], shape: tuple[int, ...]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each object's amodal and visible masks as bool arrays, checked against the image and each other."""
    amodal_masks, visible_masks = [], []
    for index, record in enumerate(objects):
        _check_obj_id(record.obj_id)
        amodal = np.asarray(record.amodal_mask).astype(bool)
        visible = np.asarray(record.visible_mask).astype(bool)
        for kind, mask in (("amodal", amodal), ("visible", visible)):
            if mask.shape != shape:
                raise ValueError(
                    f"object {index}: {kind} mask shape {mask.shape} does not match the image's {shape}"
                )
        if np.any(visible & ~amodal):
            raise ValueError(f"object {index}: visible mask has pixels outside its amodal mask")
        amodal_masks.append(amodal)
        visible_masks.append(visible)
    return amodal_masks, visible_masks


def _annotations(
    objects: list[BopObjectRecord], amodal_masks: list[np.ndarray], visible_masks: list[np.ndarray], has_depth: np.ndarray
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The frame's ``scene_gt`` entries (poses in millimetres) and ``scene_gt_info`` entries (boxes, pixel counts)."""
    gt_entries: list[dict[str, Any]] = []
    info_entries: list[dict[str, Any]] = []
    for record, amodal, visible in zip(objects, amodal_masks, visible_masks, strict=True):
        matrix = record.pose.as_matrix()
        gt_entries.append(
            {
                "cam_R_m2c": matrix[:3, :3].reshape(-1).tolist(),
                "cam_t_m2c": (matrix[:3, 3] * 1000.0).tolist(),
                "obj_id": int(record.obj_id),
            }
        )
        count_all = int(amodal.sum())
        count_visible = int(visible.sum())
        info_entries.append(
            {
                "bbox_obj": _bbox_xywh(amodal),
                "bbox_visib": _bbox_xywh(visible),
                "px_count_all": count_all,
                "px_count_valid": int((amodal & has_depth).sum()),
                "px_count_visib": count_visible,
                "visib_fract": count_visible / count_all if count_all else 0.0,
            }
        )
    return gt_entries, info_entries


def _remove_stale_masks(scene_url: str, im_id: int, object_count: int) -> None:
    """Rewriting a frame with fewer objects must not leave masks of objects that are gone."""
    fs, scene_path = url_to_fs(scene_url)
    stale = re.compile(rf"^{im_id:06d}_(\d{{6}})\.png$")
    for folder in (AMODAL_MASK_FOLDER, VISIBLE_MASK_FOLDER):
        for name, is_dir in list_children(fs, f"{scene_path}/{folder}"):
            match = stale.match(name)
            if match and not is_dir and int(match.group(1)) >= object_count:
                fs.rm_file(f"{scene_path}/{folder}/{name}")
