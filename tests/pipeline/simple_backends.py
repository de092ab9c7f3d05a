"""Small but real backends for testing the scene graph without the classical ones.

The test frame is a fronto-parallel table at z = 1 m with boxes standing in front of it, so
thresholding depth finds the objects and a box around each partial cloud is a fair shape.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
import trimesh
from scipy import ndimage

from scenecomplete.model import CameraIntrinsics, ObjectPrompt, Pose, RGBDFrame
from scenecomplete.simulation import MujocoExportConfig
from scenecomplete.stages.contracts import AmodalView, GeneratedShape, Registration, Segment, Segmentation
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import inpainting_input, select_non_overlapping

TABLE_DEPTH = 1.0


def components(frame: RGBDFrame) -> list[np.ndarray]:
    labels, count = ndimage.label(frame.valid_depth & (frame.depth < TABLE_DEPTH - 0.02))
    return [labels == i for i in range(1, count + 1) if (labels == i).sum() >= 20]


class ThresholdEnumerate:
    def enumerate(self, frame):
        return [ObjectPrompt(text=f"object {i}") for i, _ in enumerate(components(frame))]


class ThresholdSegment:
    def segment(self, frame, prompts):
        segments = [Segment(mask=m, prompt=prompts[i] if i < len(prompts) else ObjectPrompt(text="object"), score=0.9) for i, m in enumerate(components(frame))]
        plane = np.array([0.0, 0.0, -1.0, TABLE_DEPTH])
        return Segmentation(segments=select_non_overlapping(segments), table_plane=plane, message="" if segments else "empty table")


class CopyInpaint:
    def inpaint(self, context, object_index, seed):
        built = inpainting_input(context.frame.rgb, context.masks, object_index)
        rgb = np.full(context.frame.rgb.shape, 255, np.uint8)
        x0, y0, x1, y1 = built.crop
        rgb[y0:y1, x0:x1] = built.image
        return AmodalView(mask=context.masks[object_index], rgb=rgb, crop=built.crop)


class BoxGenerate:
    """A box around the partial cloud, extended back to the table; seeds pad it by 2 mm each."""

    def generate(self, request, seed):
        low, high = request.points.min(axis=0), request.points.max(axis=0)
        high[2] = TABLE_DEPTH
        pad = 0.002 * seed
        box = trimesh.creation.box(extents=high - low + 2 * pad)
        box.apply_translation((low + high) / 2)
        camera: CameraIntrinsics = request.context.frame.intrinsics
        return GeneratedShape(mesh=box, view_pose=Pose.identity(), view_intrinsics=camera, metric=True)


class UnitScale:
    def scale(self, request, shape):
        return 1.0


class IdentityRegister:
    def register(self, request, mesh, initial):
        distance = np.abs(trimesh.proximity.signed_distance(mesh, request.points[:200]))
        inliers = distance < 0.005
        rmse = float(np.sqrt(np.mean(distance[inliers] ** 2))) if inliers.any() else 1.0
        return Registration(pose=initial, fitness=float(inliers.mean()), rmse=rmse)


class SmallestSelect:
    """Prefers the tightest box: the one whose volume is smallest."""

    def select(self, context, candidates):
        scores = {(c.object_index, c.hypothesis_index): -float(c.mesh_in_camera.volume) for c in candidates}
        ranking: dict[int, list[int]] = {}
        for (obj, hyp), _ in sorted(scores.items(), key=lambda kv: -kv[1]):
            ranking.setdefault(obj, []).append(hyp)
        from scenecomplete.stages.contracts import Selection

        return Selection(ranking=ranking, scores=scores)


def _config(stage_name: str, backend_type: type, version_value: str = "1") -> type[BackendConfig]:
    class Config(BackendConfig):
        stage: ClassVar[str] = stage_name
        name: ClassVar[str] = "simple"
        version: ClassVar[str] = version_value

        def build(self):
            return backend_type()

    Config.__name__ = f"Simple{stage_name.title()}Config"
    return Config


class SimpleSimulateConfig(MujocoExportConfig):
    """The real export and settle check, made cheap: one convex hull per object, 0.2 s simulated."""

    name: ClassVar[str] = "simple"
    decomposition: Literal["coacd", "vhacd", "convex_hull"] = "convex_hull"
    settle_s: float = 0.2


SIMPLE = {
    "enumerate": _config("enumerate", ThresholdEnumerate),
    "segment": _config("segment", ThresholdSegment),
    "inpaint": _config("inpaint", CopyInpaint),
    "generate": _config("generate", BoxGenerate),
    "scale": _config("scale", UnitScale),
    "register": _config("register", IdentityRegister),
    "select": _config("select", SmallestSelect),
    "simulate": SimpleSimulateConfig,
}
REGISTER_V2 = _config("register", IdentityRegister, "2")


def box_frame(scene_id: str = "boxes", boxes=((-0.1, 0.0), (0.1, 0.02)), size=(96, 72)) -> RGBDFrame:
    """A frame of boxes (8 cm, 20 cm in front of the table) at the given (x, y) centres."""
    width, height = size
    camera = CameraIntrinsics(fx=80.0, fy=80.0, cx=width / 2 - 0.5, cy=height / 2 - 0.5, width=width, height=height)
    depth = np.full((height, width), TABLE_DEPTH, np.float32)
    rgb = np.full((height, width, 3), 200, np.uint8)
    for k, (x, y) in enumerate(boxes):
        z = TABLE_DEPTH - 0.2
        u0, u1 = camera.fx * (x - 0.04) / z + camera.cx, camera.fx * (x + 0.04) / z + camera.cx
        v0, v1 = camera.fy * (y - 0.04) / z + camera.cy, camera.fy * (y + 0.04) / z + camera.cy
        depth[int(v0) : int(v1), int(u0) : int(u1)] = z
        rgb[int(v0) : int(v1), int(u0) : int(u1)] = [(200, 30, 30), (30, 30, 200), (30, 200, 30)][k % 3]
    return RGBDFrame(scene_id, rgb, depth, camera)
