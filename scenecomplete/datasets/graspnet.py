"""GraspNet-1Billion (Fang et al., CVPR 2020).

Layout under the dataset root::

    scenes/scene_XXXX/{realsense,kinect}/
        rgb/NNNN.png        8-bit colour
        depth/NNNN.png      16-bit depth, ``factor_depth`` units per metre (0 = no return)
        label/NNNN.png      per-pixel object id + 1 (0 = background)
        meta/NNNN.mat       poses (3, 4, N) object-to-camera in metres, cls_indexes (N,) object
                            id + 1, intrinsic_matrix (3, 3), factor_depth (1, 1)
        camera_poses.npy    (256, 4, 4) camera NNNN -> camera 0          (optional)
        cam0_wrt_table.npy  (4, 4) camera 0 -> table frame, z normal    (optional)
    models/XXX/nontextured.ply   object XXX (3 digits), metres

Scene ids are ``scene_0000-realsense-0000`` (scene, camera, frame).
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from scenecomplete.datasets.base import DatasetReader
from scenecomplete.datasets.io import (
    build_frame,
    check_image_size,
    join_url,
    list_children,
    make_pose,
    read_depth,
    read_file_bytes,
    read_label_image,
    read_rgb,
)
from scenecomplete.errors import ConfigError, InputError
from scenecomplete.model import GroundTruth, GroundTruthObject, Pose, SceneSample
from scenecomplete.storage.s3 import url_to_fs
from scenecomplete.validation import check_scene_id

CAMERAS = ("realsense", "kinect")

_SCENE_FOLDER = re.compile(r"^scene_(\d{4})$")
_FRAME_FILE = re.compile(r"^(\d{4})\.png$")
_SCENE_ID = re.compile(r"^scene_(\d{4})-(realsense|kinect)-(\d{4})$")


@dataclass(frozen=True)
class GraspNetMeta:
    """The content of one ``meta/NNNN.mat``, checked.

    Attributes:
        poses: one object-to-camera pose per annotated object, metres.
        object_ids: ``(N,)`` int, the dataset's object ids (``cls_indexes - 1``).
        label_values: ``(N,)`` int, each object's value in the label image (``cls_indexes``).
        K: ``(3, 3)`` float64 intrinsic matrix, pixels.
        factor_depth: depth units per metre (1000 for millimetres).
    """

    poses: list[Pose]
    object_ids: np.ndarray
    label_values: np.ndarray
    K: np.ndarray
    factor_depth: float


def read_graspnet_meta(url: str) -> GraspNetMeta:
    """Read and check a GraspNet ``meta/NNNN.mat`` (MATLAB v5, via :func:`scipy.io.loadmat`)."""
    import scipy.io

    data = read_file_bytes(url)
    try:
        mat = scipy.io.loadmat(io.BytesIO(data))
    except Exception as error:  # scipy raises several unrelated types for a damaged file
        raise InputError(url, f"not a readable MATLAB .mat file ({type(error).__name__}: {error})") from error

    def field(name: str) -> np.ndarray:
        if name not in mat:
            raise InputError(url, f"missing field {name!r}")
        value = np.asarray(mat[name])
        if not np.issubdtype(value.dtype, np.number):
            raise InputError(url, f"field {name!r} must be numeric, got {value.dtype}")
        return value

    poses = field("poses").astype(np.float64)
    if poses.shape == (3, 4):  # one object; some writers drop the trailing axis
        poses = poses[:, :, None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4):
        raise InputError(url, f"field 'poses' must have shape (3, 4, N), got {poses.shape}")
    cls_indexes = field("cls_indexes").reshape(-1)
    if cls_indexes.size != poses.shape[2]:
        raise InputError(
            url, f"field 'cls_indexes' has {cls_indexes.size} entries but 'poses' has {poses.shape[2]} poses"
        )
    if not np.all(np.isfinite(cls_indexes)) or np.any(cls_indexes != np.round(cls_indexes)) or np.any(cls_indexes < 1):
        raise InputError(url, f"field 'cls_indexes' must hold integers >= 1, got {cls_indexes.tolist()}")
    label_values = cls_indexes.astype(np.int64)
    K = field("intrinsic_matrix").astype(np.float64)
    if K.shape != (3, 3):
        raise InputError(url, f"field 'intrinsic_matrix' must be 3x3, got shape {K.shape}")
    factor = field("factor_depth").reshape(-1)
    if factor.size != 1 or not np.isfinite(factor[0]) or factor[0] <= 0:
        raise InputError(url, f"field 'factor_depth' must be one positive number, got {factor.tolist()}")
    pose_list = [
        make_pose(poses[:, :3, i], poses[:, 3, i], url, f"object {i} (cls_index {label_values[i]})")
        for i in range(poses.shape[2])
    ]
    return GraspNetMeta(
        poses=pose_list,
        object_ids=label_values - 1,
        label_values=label_values,
        K=K,
        factor_depth=float(factor[0]),
    )


def _read_npy(url: str, shape_check, expected: str) -> np.ndarray:
    data = read_file_bytes(url)
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise InputError(url, f"not a plain NPY array ({error})") from error
    if not isinstance(array, np.ndarray) or not np.issubdtype(array.dtype, np.number) or not shape_check(array.shape):
        raise InputError(url, f"expected {expected}, got shape {getattr(array, 'shape', None)}")
    if not np.all(np.isfinite(array)):
        raise InputError(url, "contains NaN or infinity")
    return array.astype(np.float64)


def table_plane_from_graspnet(camera_to_cam0: np.ndarray, cam0_to_table: np.ndarray) -> np.ndarray:
    """The table plane ``n . x + d = 0`` in a camera's frame, normal toward the camera.

    Args:
        camera_to_cam0: ``(4, 4)`` this camera's frame to camera 0's (``camera_poses[i]``).
        cam0_to_table: ``(4, 4)`` camera 0 to the table frame (``cam0_wrt_table``), whose
            z = 0 plane is the table top.

    Returns:
        ``(4,)`` float64 ``(nx, ny, nz, d)``, unit normal, metres.
    """
    table_to_camera = np.linalg.inv(cam0_to_table @ camera_to_cam0)
    normal = table_to_camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    d = -float(normal @ table_to_camera[:3, 3])
    # "Up" is the side the camera looks from: the camera origin must be in front of the plane.
    # Orienting by it avoids depending on the sign convention of the table frame's z axis.
    if d < 0:
        normal, d = -normal, -d
    return np.array([*normal, d])


class GraspNetReader(DatasetReader):
    """Frames of GraspNet-1Billion with object poses, models and visible masks.

    Args:
        url: the dataset root (holds ``scenes/`` and ``models/``).
        camera: ``"realsense"`` (default) or ``"kinect"``; each scene was recorded with both.
        scenes: scene indices to read (e.g. ``range(100, 130)`` for the "test seen" split);
            all scenes found when omitted.
    """

    name = "graspnet"

    def __init__(self, url: str, camera: str = "realsense", scenes: Iterable[int] | None = None) -> None:
        super().__init__(url)
        if camera not in CAMERAS:
            raise ConfigError(f"GraspNet camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
        self.camera = camera
        if scenes is None:
            self.scenes: tuple[int, ...] | None = None
        else:
            indices = sorted({int(index) for index in scenes})
            if any(not 0 <= index <= 9999 for index in indices):
                raise ConfigError(f"GraspNet scene indices must be in 0..9999, got {indices}")
            self.scenes = tuple(indices)
        self._model_checked: set[int] = set()

    def __reduce__(self):  # travels to another worker as its arguments, not its caches
        return (type(self), (self.url, self.camera, self.scenes), {"limits": self.limits})

    @classmethod
    def detect(cls, url: str) -> bool:
        """True when ``url/scenes`` holds a ``scene_XXXX`` folder with a camera folder."""
        try:
            fs, root = url_to_fs(str(url))
            for name, is_dir in list_children(fs, f"{root}/scenes"):
                if is_dir and _SCENE_FOLDER.match(name):
                    return any(fs.isdir(f"{root}/scenes/{name}/{camera}") for camera in CAMERAS)
        except (OSError, ValueError):  # an unreachable or odd URL is simply not this layout
            return False
        return False

    # ----------------------------------------------------------------- listing
    def _scene_folders(self) -> list[str]:
        found = [
            name
            for name, is_dir in list_children(self.fs, f"{self.root}/scenes")
            if is_dir and _SCENE_FOLDER.match(name)
        ]
        if self.scenes is None:
            return found
        wanted = [f"scene_{index:04d}" for index in self.scenes]
        for name in wanted:
            if name not in found:
                raise InputError(join_url(self.url, "scenes", name), "scene folder does not exist")
        return wanted

    def scene_ids(self) -> list[str]:
        """Ids of every frame with an RGB image; lists folders, reads no file."""
        ids = []
        for scene in self._scene_folders():
            for name, is_dir in list_children(self.fs, f"{self.root}/scenes/{scene}/{self.camera}/rgb"):
                match = _FRAME_FILE.match(name)
                if match and not is_dir:
                    ids.append(f"{scene}-{self.camera}-{match.group(1)}")
        return sorted(ids)

    # ----------------------------------------------------------------- reading
    def read(self, scene_id: str) -> SceneSample:
        """One frame with every annotated object's pose, model and visible mask."""
        check_scene_id(scene_id, self.url)
        match = _SCENE_ID.match(scene_id)
        if match is None or match.group(2) != self.camera:
            raise self._unknown(scene_id)
        scene_index, frame_name = int(match.group(1)), match.group(3)
        if self.scenes is not None and scene_index not in self.scenes:
            raise self._unknown(scene_id)
        camera_dir = f"scenes/scene_{scene_index:04d}/{self.camera}"
        rgb_url = join_url(self.url, camera_dir, "rgb", f"{frame_name}.png")
        if not self.fs.exists(f"{self.root}/{camera_dir}/rgb/{frame_name}.png"):
            raise self._unknown(scene_id)
        depth_url = join_url(self.url, camera_dir, "depth", f"{frame_name}.png")
        label_url = join_url(self.url, camera_dir, "label", f"{frame_name}.png")
        meta_url = join_url(self.url, camera_dir, "meta", f"{frame_name}.mat")

        meta = read_graspnet_meta(meta_url)
        rgb = read_rgb(rgb_url, self.limits)
        depth_m = read_depth(depth_url, 1.0 / meta.factor_depth, self.limits)
        frame = build_frame(
            scene_id, rgb, depth_m, meta.K, rgb_url=rgb_url, depth_url=depth_url, camera_url=meta_url, source=rgb_url,
            limits=self.limits,
        )
        label = read_label_image(label_url, self.limits)
        check_image_size(label, rgb.shape[:2], label_url, rgb_url)

        objects = []
        for instance, (pose, object_id, label_value) in enumerate(zip(meta.poses, meta.object_ids, meta.label_values, strict=True)):
            objects.append(
                GroundTruthObject(
                    object_id=int(object_id),
                    instance_id=instance,
                    name=f"graspnet_{int(object_id):03d}",
                    pose=pose,
                    mesh_source=self._model_url(int(object_id)),
                    mesh_unit_scale=1.0,
                    visible_mask=label == label_value,
                    amodal_mask=None,
                    visible_fraction=None,
                )
            )
        table_plane = self._table_plane(camera_dir, int(frame_name))
        ground_truth = GroundTruth(objects=objects, table_plane=table_plane)
        return SceneSample(frame=frame, ground_truth=ground_truth, dataset=self.name)

    def _model_url(self, object_id: int) -> str:
        """URL of the object's model; its absence is reported here, not later when a metric
        first loads it."""
        url = join_url(self.url, "models", f"{object_id:03d}", "nontextured.ply")
        if object_id not in self._model_checked:
            if not self.fs.exists(f"{self.root}/models/{object_id:03d}/nontextured.ply"):
                raise InputError(url, "object model does not exist")
            self._model_checked.add(object_id)
        return url

    def _table_plane(self, camera_dir: str, frame_index: int) -> np.ndarray | None:
        """The table plane from the scene's camera trajectory, where both files are present."""
        poses_path = f"{self.root}/{camera_dir}/camera_poses.npy"
        table_path = f"{self.root}/{camera_dir}/cam0_wrt_table.npy"
        if not (self.fs.exists(poses_path) and self.fs.exists(table_path)):
            return None
        poses_url = join_url(self.url, camera_dir, "camera_poses.npy")
        camera_poses = _read_npy(
            poses_url, lambda s: len(s) == 3 and s[1:] == (4, 4) and s[0] > frame_index, f"(>{frame_index}, 4, 4)"
        )
        table_url = join_url(self.url, camera_dir, "cam0_wrt_table.npy")
        cam0_to_table = _read_npy(table_url, lambda s: s == (4, 4), "(4, 4)")
        try:
            return table_plane_from_graspnet(camera_poses[frame_index], cam0_to_table)
        except np.linalg.LinAlgError as error:
            raise InputError(table_url, f"camera-to-table transform is not invertible ({error})") from error
