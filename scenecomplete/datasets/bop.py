"""The BOP format (Hodan et al., https://github.com/thodan/bop_toolkit), which covers YCB-Video.

Layout under the dataset root::

    models/obj_XXXXXX.ply            object models, millimetres
    models/models_info.json          {obj_id: {diameter, min_x, ..., size_z, [name]}}, mm
    <split>/<scene:06d>/             any split: test, train_pbr, val, ...
        rgb/<im:06d>.png|jpg         8-bit colour
        depth/<im:06d>.png           16-bit; depth units x depth_scale = millimetres
        scene_camera.json            {im_id: {cam_K: 9 row-major, depth_scale, [table_plane]}}
        scene_gt.json                {im_id: [{obj_id, cam_R_m2c: 9 row-major, cam_t_m2c: 3 mm}]}
        scene_gt_info.json           {im_id: [{visib_fract, px_count_all, px_count_visib, ...}]}
        mask/<im:06d>_<k:06d>.png    amodal silhouette of the k-th annotated object (optional)
        mask_visib/<im:06d>_<k:06d>.png   its visible part (optional)

Scene ids are ``{split}-{scene:06d}-{im:06d}``; a split folder whose name is not a valid id part
gets one as an upstream folder does (``assign_scene_ids``), so an odd folder costs nothing. Inside the library depth and translations are
metres; model files stay in millimetres and carry ``mesh_unit_scale = 0.001``.

``table_plane`` is this project's extension, not BOP's: ``[nx, ny, nz, d]`` with ``n . x + d = 0``
in the camera frame, ``d`` in millimetres like every BOP length, normal pointing up. The
benchmark generator knows the table exactly and the grasp metric needs it; BOP tools ignore the
extra key.

The writer (:func:`write_bop_models`, :func:`write_bop_frame`) lives in
:mod:`scenecomplete.datasets.bop_write` and is importable from here too: the benchmark generator
stores its renders as a BOP dataset, so one reader serves the synthetic benchmark and the real
datasets alike. File names and units: :mod:`scenecomplete.datasets.bop_layout`.
"""

from __future__ import annotations

import math
import re
import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from scenecomplete.datasets.base import DatasetReader
from scenecomplete.datasets.bop_layout import (
    AMODAL_MASK_FOLDER,
    CAMERA_FILE,
    GT_FILE,
    GT_INFO_FILE,
    MODEL_UNIT_SCALE,
    MODELS_INFO_FILE,
    VISIBLE_MASK_FOLDER,
    _is_int,
    _mask_file_name,
    _model_file_name,
)

# The writer's names, importable from here as before the split.
from scenecomplete.datasets.bop_write import BopObjectRecord as BopObjectRecord
from scenecomplete.datasets.bop_write import encode_bop_depth as encode_bop_depth
from scenecomplete.datasets.bop_write import write_bop_frame as write_bop_frame
from scenecomplete.datasets.bop_write import write_bop_models as write_bop_models
from scenecomplete.datasets.io import (
    build_frame,
    check_image_size,
    join_url,
    list_children,
    make_pose,
    read_depth,
    read_json,
    read_label_image,
    read_rgb,
)
from scenecomplete.datasets.upstream import assign_scene_ids
from scenecomplete.errors import InputError
from scenecomplete.model import GroundTruth, GroundTruthObject, SceneSample
from scenecomplete.storage.s3 import url_to_fs
from scenecomplete.validation import check_scene_id

_SIX_DIGITS = re.compile(r"^\d{6}$")
_RGB_FILE = re.compile(r"^(\d{6})\.(png|jpg|jpeg)$")
_RGB_EXTENSIONS = ("png", "jpg", "jpeg")
_JSON_CACHE_SIZE = 6  # the three scene files of the last two scenes: frames are read in order


def _looks_like_split(fs: Any, path: str) -> bool:
    """A split folder holds six-digit scene folders with a ``scene_camera.json``.

    Only the first few scene folders are probed: every scene of a split has the file, and a
    non-BOP folder with thousands of subfolders must not cost thousands of requests.
    """
    probed = 0
    for name, is_dir in list_children(fs, path):
        if is_dir and _SIX_DIGITS.match(name):
            if fs.exists(f"{path}/{name}/{CAMERA_FILE}"):
                return True
            probed += 1
            if probed >= 3:
                return False
    return False


def _numbers(value: Any, count: int, source: str, what: str) -> np.ndarray:
    """``count`` finite numbers from a JSON list, or an InputError against ``source``."""
    if not isinstance(value, list) or len(value) != count or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    ):
        raise InputError(source, f"{what} must be a list of {count} numbers, got {value!r}")
    array = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise InputError(source, f"{what} contains NaN or infinity")
    return array


class BopReader(DatasetReader):
    """Frames of a BOP dataset with poses, models, amodal and visible masks.

    Args:
        url: the dataset root (holds ``models/`` and the split folders).
        splits: the split folder(s) to read, e.g. ``"test"`` or ``["test", "val"]``; every
            folder that looks like a split when omitted.
        models_folder: the folder of object models (``models``; some datasets also ship
            ``models_eval`` or ``models_fine``).

    The reader is safe to share between threads. It keeps the split list, the models listing,
    ``models_info.json`` and the JSON files of the last scenes it read, so a reader opened
    before frames were added to a scene does not see them: open a new one.
    """

    name = "bop"

    def __init__(
        self, url: str, splits: str | Sequence[str] | None = None, models_folder: str = "models"
    ) -> None:
        super().__init__(url)
        if isinstance(splits, str):
            splits = [splits]
        self.splits = None if splits is None else tuple(check_scene_id(s, join_url(self.url, s)) for s in splits)
        self.models_folder = check_scene_id(models_folder, join_url(self.url, models_folder))
        self._lock = threading.Lock()
        self._discovered_splits: dict[str, str] | None = None  # split id -> its folder's name
        self._model_files: set[str] | None = None
        self._models_info: dict[str, Any] | None = None
        self._json_cache: OrderedDict[str, Any] = OrderedDict()

    def __reduce__(self):  # travels to another worker as its arguments, not its lock and caches
        return (type(self), (self.url, self.splits, self.models_folder), {"limits": self.limits})

    @classmethod
    def detect(cls, url: str) -> bool:
        """True when some folder of ``url`` holds scene folders with ``scene_camera.json``."""
        try:
            fs, root = url_to_fs(str(url))
            return any(is_dir and _looks_like_split(fs, f"{root}/{name}") for name, is_dir in list_children(fs, root))
        except (OSError, ValueError):  # an unreachable or odd URL is simply not this layout
            return False

    # ----------------------------------------------------------------- listing
    def split_names(self) -> tuple[str, ...]:
        """The splits this reader reads, as they appear in scene ids: the requested ones, or
        every split-like folder."""
        if self.splits is not None:
            return self.splits
        return tuple(self._split_folders())

    def _split_folders(self) -> dict[str, str]:
        if self.splits is not None:
            return {split: split for split in self.splits}
        with self._lock:
            if self._discovered_splits is None:
                names = [
                    name
                    for name, is_dir in list_children(self.fs, self.root)
                    if is_dir and _looks_like_split(self.fs, f"{self.root}/{name}")
                ]
                self._discovered_splits = {split: name for name, split in assign_scene_ids(names).items()}
            return self._discovered_splits

    def scene_ids(self) -> list[str]:
        """Ids of every frame with an RGB image; lists folders, reads no file."""
        ids: list[str] = []
        for split, folder in self._split_folders().items():
            split_path = f"{self.root}/{folder}"
            if self.splits is not None and not self.fs.isdir(split_path):
                raise InputError(join_url(self.url, split), "split folder does not exist")
            for scene, is_dir in list_children(self.fs, split_path):
                if not (is_dir and _SIX_DIGITS.match(scene)):
                    continue
                images = {
                    match.group(1)
                    for name, is_file_a_dir in list_children(self.fs, f"{split_path}/{scene}/rgb")
                    if not is_file_a_dir and (match := _RGB_FILE.match(name))
                }
                ids.extend(f"{split}-{scene}-{image}" for image in images)
        return sorted(ids)

    # ----------------------------------------------------------------- reading
    def read(self, scene_id: str) -> SceneSample:
        """One frame with its annotation (``ground_truth`` is None where a scene has no
        ``scene_gt.json``, as in the test splits published without ground truth)."""
        check_scene_id(scene_id, self.url)
        parts = scene_id.rsplit("-", 2)
        if len(parts) != 3 or not (_SIX_DIGITS.match(parts[1]) and _SIX_DIGITS.match(parts[2])):
            raise self._unknown(scene_id)
        split, scene, image = parts
        folder = self._split_folders().get(split)
        if folder is None:
            raise self._unknown(scene_id)
        scene_path = f"{self.root}/{folder}/{scene}"
        scene_url = join_url(self.url, folder, scene)
        rgb_url = None
        for extension in _RGB_EXTENSIONS:
            if self.fs.exists(f"{scene_path}/rgb/{image}.{extension}"):
                rgb_url = join_url(scene_url, "rgb", f"{image}.{extension}")
                break
        if rgb_url is None:
            raise self._unknown(scene_id)
        im_id = int(image)

        camera_url = join_url(scene_url, CAMERA_FILE)
        K, depth_scale = self._camera(camera_url, im_id)
        depth_url = join_url(scene_url, "depth", f"{image}.png")
        rgb = read_rgb(rgb_url, self.limits)
        depth_m = read_depth(depth_url, depth_scale / 1000.0, self.limits)
        frame = build_frame(
            scene_id, rgb, depth_m, K, rgb_url=rgb_url, depth_url=depth_url, camera_url=camera_url, source=rgb_url,
            limits=self.limits,
        )
        ground_truth = self._ground_truth(scene_path, scene_url, im_id, rgb_url, frame.shape)
        if ground_truth is not None:
            ground_truth.table_plane = self._table_plane(camera_url, im_id)
        return SceneSample(frame=frame, ground_truth=ground_truth, dataset=self.name)

    def _camera(self, camera_url: str, im_id: int) -> tuple[np.ndarray, float]:
        """``(3, 3)`` intrinsic matrix and the depth scale (depth units x scale = mm)."""
        entry = self._entry(camera_url, im_id)
        if not isinstance(entry, dict):
            raise InputError(camera_url, f"image {im_id}: entry must be an object, got {entry!r}")
        for key in ("cam_K", "depth_scale"):
            if key not in entry:
                raise InputError(camera_url, f"image {im_id}: missing {key!r}")
        K = _numbers(entry["cam_K"], 9, camera_url, f"image {im_id}: cam_K").reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(
                camera_url, f"image {im_id}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}"
            )
        depth_scale = entry["depth_scale"]
        if not isinstance(depth_scale, (int, float)) or isinstance(depth_scale, bool) or not (
            math.isfinite(depth_scale) and depth_scale > 0
        ):
            raise InputError(camera_url, f"image {im_id}: depth_scale must be a positive number, got {depth_scale!r}")
        return K, float(depth_scale)

    def _table_plane(self, camera_url: str, im_id: int) -> np.ndarray | None:
        """``(4,)`` table plane in metres from the entry's ``table_plane`` (mm), where present."""
        value = self._entry(camera_url, im_id).get("table_plane")
        if value is None:
            return None
        plane = _numbers(value, 4, camera_url, f"image {im_id}: table_plane")
        norm = float(np.linalg.norm(plane[:3]))
        if norm < 1e-9:
            raise InputError(camera_url, f"image {im_id}: table_plane normal is zero")
        return np.array([*(plane[:3] / norm), plane[3] / norm / 1000.0])

    def _ground_truth(
        self, scene_path: str, scene_url: str, im_id: int, rgb_url: str, shape: tuple[int, int]
    ) -> GroundTruth | None:
        gt_url = join_url(scene_url, GT_FILE)
        if not self.fs.exists(f"{scene_path}/{GT_FILE}"):
            return None
        annotations = self._entry(gt_url, im_id)
        if not isinstance(annotations, list):
            raise InputError(gt_url, f"image {im_id}: expected a list of objects, got {type(annotations).__name__}")
        info = None
        info_url = join_url(scene_url, GT_INFO_FILE)
        if self.fs.exists(f"{scene_path}/{GT_INFO_FILE}"):
            info = self._entry(info_url, im_id)
            if not isinstance(info, list) or len(info) != len(annotations):
                count = len(info) if isinstance(info, list) else type(info).__name__
                raise InputError(
                    info_url,
                    f"image {im_id}: expected a list of {len(annotations)} entries like {GT_FILE}, got {count}",
                )
        has_amodal = self.fs.isdir(f"{scene_path}/{AMODAL_MASK_FOLDER}")
        has_visible = self.fs.isdir(f"{scene_path}/{VISIBLE_MASK_FOLDER}")

        objects = []
        for index, annotation in enumerate(annotations):
            what = f"image {im_id}, object {index}"
            if not isinstance(annotation, dict):
                raise InputError(gt_url, f"{what}: entry must be an object, got {annotation!r}")
            for key in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
                if key not in annotation:
                    raise InputError(gt_url, f"{what}: missing {key!r}")
            obj_id = annotation["obj_id"]
            if not _is_int(obj_id) or obj_id < 0:
                raise InputError(gt_url, f"{what}: obj_id must be a non-negative integer, got {obj_id!r}")
            rotation = _numbers(annotation["cam_R_m2c"], 9, gt_url, f"{what}: cam_R_m2c")
            translation_mm = _numbers(annotation["cam_t_m2c"], 3, gt_url, f"{what}: cam_t_m2c")
            pose = make_pose(rotation, translation_mm / 1000.0, gt_url, what)
            amodal = self._mask(scene_url, AMODAL_MASK_FOLDER, im_id, index, has_amodal, rgb_url, shape)
            visible = self._mask(scene_url, VISIBLE_MASK_FOLDER, im_id, index, has_visible, rgb_url, shape)
            fraction = None if info is None else self._visible_fraction(info[index], info_url, what)
            if fraction is None and amodal is not None and visible is not None:
                amodal_count = int(amodal.sum())
                fraction = float(visible.sum()) / amodal_count if amodal_count else 0.0
            objects.append(
                GroundTruthObject(
                    object_id=obj_id,
                    instance_id=index,
                    name=self._object_name(obj_id),
                    pose=pose,
                    mesh_source=self._model_url(obj_id),
                    mesh_unit_scale=MODEL_UNIT_SCALE,
                    visible_mask=visible,
                    amodal_mask=amodal,
                    visible_fraction=fraction,
                )
            )
        return GroundTruth(objects=objects)

    @staticmethod
    def _visible_fraction(entry: Any, info_url: str, what: str) -> float | None:
        if not isinstance(entry, dict):
            raise InputError(info_url, f"{what}: entry must be an object, got {entry!r}")
        value = entry.get("visib_fract")
        if value is None:
            return None
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0.0 <= value <= 1.0:
            raise InputError(info_url, f"{what}: visib_fract must be a number in [0, 1], got {value!r}")
        return float(value)

    def _mask(
        self,
        scene_url: str,
        folder: str,
        im_id: int,
        gt_index: int,
        folder_exists: bool,
        rgb_url: str,
        shape: tuple[int, int],
    ) -> np.ndarray | None:
        """``(H, W)`` bool mask, or None where the scene has no such mask folder at all (a
        folder that is there but lacks this object's file is a missing file)."""
        if not folder_exists:
            return None
        url = join_url(scene_url, folder, _mask_file_name(im_id, gt_index))
        mask = read_label_image(url, self.limits)
        check_image_size(mask, shape, url, rgb_url)
        return mask > 0

    # ----------------------------------------------------------------- models
    def _model_url(self, obj_id: int) -> str:
        """URL of the object's model; checked against one listing of the models folder, so a
        missing model is reported at read time rather than when a metric first loads it."""
        url = join_url(self.url, self.models_folder, _model_file_name(obj_id))
        with self._lock:
            if self._model_files is None:
                self._model_files = {
                    name for name, is_dir in list_children(self.fs, f"{self.root}/{self.models_folder}") if not is_dir
                }
            present = _model_file_name(obj_id) in self._model_files
        if not present:
            raise InputError(url, "object model does not exist")
        return url

    def _object_name(self, obj_id: int) -> str:
        """``models_info.json``'s ``name`` where it has one (the generator writes it), else
        ``obj_XXXXXX`` as BOP names its files."""
        with self._lock:
            if self._models_info is None:
                info_path = f"{self.root}/{self.models_folder}/{MODELS_INFO_FILE}"
                info_url = join_url(self.url, self.models_folder, MODELS_INFO_FILE)
                info = read_json(info_url) if self.fs.exists(info_path) else {}
                if not isinstance(info, dict):
                    raise InputError(info_url, "expected a JSON object keyed by object id")
                self._models_info = info
            entry = self._models_info.get(str(obj_id))
        if isinstance(entry, dict) and isinstance(entry.get("name"), str) and entry["name"]:
            return entry["name"]
        return f"obj_{obj_id:06d}"

    # ----------------------------------------------------------------- scene JSON files
    def _entry(self, url: str, im_id: int) -> Any:
        """The entry of image ``im_id`` in one of a scene's JSON files."""
        document = self._scene_json(url)
        if str(im_id) not in document:
            raise InputError(url, f"no entry for image {im_id}")
        return document[str(im_id)]

    def _scene_json(self, url: str) -> dict[str, Any]:
        """A scene's JSON file, parsed once for the consecutive frames of that scene."""
        with self._lock:
            if url in self._json_cache:
                self._json_cache.move_to_end(url)
                return self._json_cache[url]
        document = read_json(url)
        if not isinstance(document, dict):
            raise InputError(url, f"expected a JSON object keyed by image id, got {type(document).__name__}")
        with self._lock:
            self._json_cache[url] = document
            while len(self._json_cache) > _JSON_CACHE_SIZE:
                self._json_cache.popitem(last=False)
        return document


# =============================================================================================
# Writing
