"""Tiny datasets written in each on-disk format, for the reader tests.

The fixtures write files with OpenCV, ``json`` and ``scipy.io.savemat`` directly, never with the
library's own writers, so a reader is tested against the format and not against its twin.
Every builder writes the same synthetic frame (:func:`synthetic_frame`): a table at 0.8 m and
two boxes, the second one in front of and partly hiding the first.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import trimesh
from scipy.spatial.transform import Rotation

HEIGHT, WIDTH = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])


@dataclass
class SyntheticObject:
    """One box of the synthetic frame; ``rotation`` / ``translation_m`` are object-to-camera."""

    obj_id: int
    rotation: np.ndarray  # (3, 3)
    translation_m: np.ndarray  # (3,) metres
    amodal: np.ndarray  # (H, W) bool
    visible: np.ndarray  # (H, W) bool
    size_m: tuple[float, float, float]

    @property
    def pose_matrix(self) -> np.ndarray:
        matrix = np.eye(4)
        matrix[:3, :3] = self.rotation
        matrix[:3, 3] = self.translation_m
        return matrix


@dataclass
class SyntheticFrame:
    """What every builder writes: ``depth_mm`` is the exact uint16 millimetre image."""

    rgb: np.ndarray  # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray  # (H, W) uint16 millimetres, 0 = no return
    K: np.ndarray  # (3, 3)
    objects: list[SyntheticObject] = field(default_factory=list)

    @property
    def depth_m(self) -> np.ndarray:
        return self.depth_mm.astype(np.float64) / 1000.0


def synthetic_frame(seed: int = 0) -> SyntheticFrame:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
    depth = np.full((HEIGHT, WIDTH), 800, dtype=np.uint16)
    back = np.zeros((HEIGHT, WIDTH), bool)
    back[8:30, 6:30] = True
    front = np.zeros((HEIGHT, WIDTH), bool)
    front[20:42, 22:52] = True
    depth[back] = 612
    depth[front] = 547
    depth[0, :5] = 0  # holes: the sensor returned nothing there
    objects = [
        SyntheticObject(
            obj_id=1,
            rotation=Rotation.from_rotvec([0.1, -0.4, 0.3]).as_matrix(),
            translation_m=np.array([-0.05, -0.03, 0.62]),
            amodal=back,
            visible=back & ~front,
            size_m=(0.04, 0.06, 0.03),
        ),
        SyntheticObject(
            obj_id=6,
            rotation=Rotation.from_rotvec([-0.7, 0.2, 1.1]).as_matrix(),
            translation_m=np.array([0.04, 0.05, 0.55]),
            amodal=front,
            visible=front.copy(),
            size_m=(0.05, 0.03, 0.02),
        ),
    ]
    return SyntheticFrame(rgb=rgb, depth_mm=depth, K=K.copy(), objects=objects)


# ---------------------------------------------------------------------------------------------
# Raw file helpers (used by the builders and by the tests that break a dataset on purpose).


class Files:
    """Writers of raw files: what a dataset on disk is made of."""

    @staticmethod
    def png(path: Path, image: np.ndarray) -> Path:
        """Write ``(H, W)`` uint8/uint16 or ``(H, W, 3)`` uint8 RGB as PNG."""
        path.parent.mkdir(parents=True, exist_ok=True)
        array = image[:, :, ::-1] if image.ndim == 3 else image
        assert cv2.imwrite(str(path), np.ascontiguousarray(array))
        return path

    @staticmethod
    def jpg(path: Path, image: np.ndarray) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 100])
        return path

    @staticmethod
    def json(path: Path, document) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(document))
        return path

    @staticmethod
    def corrupt(path: Path) -> Path:
        """Overwrite a file with bytes no decoder accepts."""
        path.write_bytes(b"\x89PNG\r\n\x1a\n this is not really an image or a .mat file")
        return path

    @staticmethod
    def box_mesh(size_m: tuple[float, float, float], scale: float = 1.0) -> trimesh.Trimesh:
        mesh = trimesh.creation.box(extents=size_m)
        mesh.apply_scale(scale)
        return mesh


# ---------------------------------------------------------------------------------------------
# Builders, one per layout.


def write_upstream_folder(folder: Path, frame: SyntheticFrame) -> Path:
    """``folder/{rgb.png, depth.png (uint16 mm), cam_K.txt}``."""
    Files.png(folder / "rgb.png", frame.rgb)
    Files.png(folder / "depth.png", frame.depth_mm)
    np.savetxt(folder / "cam_K.txt", frame.K)
    return folder


GRASPNET_FACTOR_DEPTH = 1000.0


def write_graspnet(root: Path, frame: SyntheticFrame) -> Path:
    """Scenes 0 (frames 0 and 1, realsense; frame 0, kinect) and 3 (frame 0, realsense).

    Each frame's meta.mat has the real field names and shapes: ``poses`` (3, 4, N) metres,
    ``cls_indexes`` (1, N) object id + 1, ``intrinsic_matrix`` (3, 3), ``factor_depth`` (1, 1).
    Scene 0 realsense also has ``camera_poses.npy`` and ``cam0_wrt_table.npy``.
    """
    frames = [(0, "realsense", 0), (0, "realsense", 1), (0, "kinect", 0), (3, "realsense", 0)]
    label = np.zeros((HEIGHT, WIDTH), np.uint8)
    for obj in frame.objects:
        label[obj.visible] = obj.obj_id + 1
    poses = np.stack([obj.pose_matrix[:3, :4] for obj in frame.objects], axis=2)
    for scene, camera, index in frames:
        camera_dir = root / "scenes" / f"scene_{scene:04d}" / camera
        Files.png(camera_dir / "rgb" / f"{index:04d}.png", frame.rgb)
        Files.png(camera_dir / "depth" / f"{index:04d}.png", frame.depth_mm)
        Files.png(camera_dir / "label" / f"{index:04d}.png", label)
        (camera_dir / "meta").mkdir(parents=True, exist_ok=True)
        scipy.io.savemat(
            camera_dir / "meta" / f"{index:04d}.mat",
            {
                "poses": poses,
                "cls_indexes": np.array([[obj.obj_id + 1 for obj in frame.objects]], dtype=np.float64),
                "intrinsic_matrix": frame.K,
                "factor_depth": np.array([[GRASPNET_FACTOR_DEPTH]]),
            },
        )
    camera_dir = root / "scenes" / "scene_0000" / "realsense"
    np.save(camera_dir / "camera_poses.npy", np.stack([np.eye(4)] * 2))
    np.save(camera_dir / "cam0_wrt_table.npy", GRASPNET_CAM0_TO_TABLE)
    for obj in frame.objects:
        model_dir = root / "models" / f"{obj.obj_id:03d}"
        model_dir.mkdir(parents=True, exist_ok=True)
        Files.box_mesh(obj.size_m).export(model_dir / "nontextured.ply")
    return root


def _graspnet_cam0_to_table() -> np.ndarray:
    """A camera 0.8 m above the table looking straight down at it: table z = 0, z up, so the
    camera's +z (forward) is the table's -z."""
    matrix = np.eye(4)
    matrix[:3, :3] = np.diag([1.0, -1.0, -1.0])
    matrix[:3, 3] = [0.0, 0.0, 0.8]
    return matrix


GRASPNET_CAM0_TO_TABLE = _graspnet_cam0_to_table()

BOP_DEPTH_SCALE = 0.1  # stored units of 0.1 mm, as in YCB-Video's BOP test split


def bop_gt_entries(frame: SyntheticFrame) -> list[dict]:
    return [
        {
            "cam_R_m2c": obj.rotation.reshape(-1).tolist(),
            "cam_t_m2c": (obj.translation_m * 1000.0).tolist(),
            "obj_id": obj.obj_id,
        }
        for obj in frame.objects
    ]


def write_bop(root: Path, frame: SyntheticFrame) -> Path:
    """A BOP dataset with two splits.

    ``test/000002``: images 0 and 3, PNG, depth in 0.1 mm units, amodal and visible masks,
    ``scene_gt_info.json``. ``train_pbr/000000``: image 0 as JPEG, depth in mm, no masks, no
    ``scene_gt_info.json``. Models in mm; ``models_info.json`` names object 1 only.
    """
    scene_dir = root / "test" / "000002"
    depth_units = (frame.depth_mm.astype(np.int64) * 10).astype(np.uint16)  # 0.1 mm units
    cameras, gts, infos = {}, {}, {}
    for im_id in (0, 3):
        Files.png(scene_dir / "rgb" / f"{im_id:06d}.png", frame.rgb)
        Files.png(scene_dir / "depth" / f"{im_id:06d}.png", depth_units)
        for index, obj in enumerate(frame.objects):
            Files.png(scene_dir / "mask" / f"{im_id:06d}_{index:06d}.png", obj.amodal.astype(np.uint8) * 255)
            Files.png(scene_dir / "mask_visib" / f"{im_id:06d}_{index:06d}.png", obj.visible.astype(np.uint8) * 255)
        cameras[str(im_id)] = {"cam_K": frame.K.reshape(-1).tolist(), "depth_scale": BOP_DEPTH_SCALE}
        gts[str(im_id)] = bop_gt_entries(frame)
        infos[str(im_id)] = [
            {
                "px_count_all": int(obj.amodal.sum()),
                "px_count_visib": int(obj.visible.sum()),
                # Deliberately not the mask ratio, to show the file's number wins when present.
                "visib_fract": 0.5,
            }
            for obj in frame.objects
        ]
    Files.json(scene_dir / "scene_camera.json", cameras)
    Files.json(scene_dir / "scene_gt.json", gts)
    Files.json(scene_dir / "scene_gt_info.json", infos)

    pbr_dir = root / "train_pbr" / "000000"
    Files.jpg(pbr_dir / "rgb" / "000000.jpg", frame.rgb)
    Files.png(pbr_dir / "depth" / "000000.png", frame.depth_mm)
    Files.json(pbr_dir / "scene_camera.json", {"0": {"cam_K": frame.K.reshape(-1).tolist(), "depth_scale": 1.0}})
    Files.json(pbr_dir / "scene_gt.json", {"0": bop_gt_entries(frame)})

    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    for obj in frame.objects:
        Files.box_mesh(obj.size_m, scale=1000.0).export(models / f"obj_{obj.obj_id:06d}.ply")
    Files.json(models / "models_info.json", {"1": {"diameter": 80.0, "name": "cracker_box"}, "6": {"diameter": 60.0}})
    return root


# ---------------------------------------------------------------------------------------------
# Fixtures.


@pytest.fixture
def files() -> type[Files]:
    return Files


@pytest.fixture(name="write_upstream_folder")
def write_upstream_folder_fixture():
    """The upstream builder, for tests that need a frame folder with a particular name."""
    return write_upstream_folder


@pytest.fixture
def frame() -> SyntheticFrame:
    return synthetic_frame()


@pytest.fixture
def upstream_folder(tmp_path: Path, frame: SyntheticFrame) -> Path:
    """One upstream frame folder named ``kitchen_01``."""
    return write_upstream_folder(tmp_path / "kitchen_01", frame)


@pytest.fixture
def upstream_collection(tmp_path: Path, frame: SyntheticFrame) -> Path:
    """A folder of upstream frame folders ``a``, ``b`` and ``my scene (1)``, plus a folder that
    is not a frame (``notes``) and a hidden one."""
    root = tmp_path / "collection"
    for name in ("a", "b", "my scene (1)", ".ipynb_checkpoints"):
        write_upstream_folder(root / name, frame)
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a frame")
    return root


@pytest.fixture
def graspnet_root(tmp_path: Path, frame: SyntheticFrame) -> Path:
    return write_graspnet(tmp_path / "graspnet", frame)


@pytest.fixture
def bop_root(tmp_path: Path, frame: SyntheticFrame) -> Path:
    return write_bop(tmp_path / "ycbv", frame)
