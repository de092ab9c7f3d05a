"""RGB-D frames and their ground truth.

:class:`RGBDFrame` and :class:`SceneSample` hold arrays and live in one process: readers yield
them, stages compute on them. :class:`FrameRef` is their serialisable twin, naming the stored
images, and is what crosses process boundaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.errors import InputError
from scenecomplete.model.artifacts import ArtifactRef
from scenecomplete.model.camera import CameraIntrinsics
from scenecomplete.model.objects import Provenance
from scenecomplete.model.pose import Pose
from scenecomplete.validation import check_scene_id


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One RGB-D observation.

    Attributes:
        scene_id: identifier safe to use as a storage key component.
        rgb: ``(H, W, 3)`` uint8, RGB order.
        depth: ``(H, W)`` float32 metres; 0 where the sensor returned nothing.
        intrinsics: the camera that took both images (they are registered).
        source: where the frame came from (a path or URL), for error messages.
    """

    scene_id: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or self.scene_id
        check_scene_id(self.scene_id, where)
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise InputError(where, f"RGB image must be (H, W, 3), got shape {self.rgb.shape}")
        if self.rgb.dtype != np.uint8:
            raise InputError(where, f"RGB image must be uint8, got {self.rgb.dtype}")
        if self.depth.ndim != 2:
            raise InputError(where, f"depth image must be (H, W), got shape {self.depth.shape}")
        if self.depth.dtype != np.float32:
            raise InputError(where, f"depth must be float32 metres, got {self.depth.dtype}")
        if self.rgb.shape[:2] != self.depth.shape:
            raise InputError(
                where,
                f"RGB size {self.rgb.shape[1]}x{self.rgb.shape[0]} does not match depth size "
                f"{self.depth.shape[1]}x{self.depth.shape[0]}",
            )
        if self.depth.shape != self.intrinsics.shape:
            raise InputError(
                where,
                f"image size {self.depth.shape[1]}x{self.depth.shape[0]} does not match the camera's "
                f"{self.intrinsics.width}x{self.intrinsics.height}",
            )
        if np.any(self.depth < 0):
            raise InputError(where, "depth has negative values")
        valid = np.isfinite(self.depth) & (self.depth > 0)
        if not valid.any():
            raise InputError(where, "depth is zero or NaN everywhere: no valid measurement")
        # Read-only views: the frame cannot be changed through itself, and the caller's own
        # arrays keep their flags.
        for name in ("rgb", "depth"):
            view = getattr(self, name).view()
            view.setflags(write=False)
            object.__setattr__(self, name, view)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    @property
    def valid_depth(self) -> np.ndarray:
        """``(H, W)`` bool: where the depth is a real measurement."""
        return np.isfinite(self.depth) & (self.depth > 0)


@dataclass(eq=False)
class GroundTruthObject:
    """One annotated object of a scene.

    Attributes:
        object_id: the dataset's object (class) id.
        instance_id: index of this instance within the scene (unique per scene).
        name: human-readable object name.
        pose: object-to-camera transform, metres.
        mesh_source: path or URL of the object model, in the object frame (read by
            :func:`scenecomplete.datasets.meshes.object_mesh`).
        mesh_unit_scale: factor that converts the model file's units to metres (0.001 for mm).
        visible_mask: ``(H, W)`` bool, pixels where this object is the first surface seen.
        amodal_mask: ``(H, W)`` bool, the object's full silhouette ignoring occluders.
        visible_fraction: visible / amodal pixel count, where both masks are known.
    """

    object_id: int
    instance_id: int
    name: str
    pose: Pose
    mesh_source: str
    mesh_unit_scale: float = 1.0
    visible_mask: np.ndarray | None = None
    amodal_mask: np.ndarray | None = None
    visible_fraction: float | None = None


@dataclass(eq=False)
class GroundTruth:
    """The annotation of one frame: every object with its pose, model and masks."""

    objects: list[GroundTruthObject]
    table_plane: np.ndarray | None = None
    """``(4,)`` plane ``n . x + d = 0`` in the camera frame, normal pointing up, where known."""


@dataclass(eq=False)
class SceneSample:
    """What a dataset reader yields: a frame and, where the format has it, its ground truth."""

    frame: RGBDFrame
    ground_truth: GroundTruth | None = None
    dataset: str = ""


class FrameRef(BaseModel):
    """A stored RGB-D frame: serialisable, content-addressed."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scene_id: str
    rgb: ArtifactRef = Field(description="8-bit RGB PNG.")
    depth: ArtifactRef = Field(description="float32 metres, NPY: what every stage reads (filtered when ``ingest`` is set).")
    intrinsics: CameraIntrinsics
    source: str = Field(default="", description="Where the frame was read from.")
    raw_depth: ArtifactRef | None = Field(default=None, description="The depth as read, before the ingest filter; None without one.")
    ingest: Provenance | None = Field(default=None, description="The filter that turned raw_depth into depth; None without one.")
