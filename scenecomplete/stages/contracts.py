"""What each stage receives and returns, in memory.

These are the arrays-and-meshes views that backends compute on. Between processes the same
information travels as artifact references (see ``scenecomplete.pipeline.steps``), so a backend
never deals with storage and a storage change never touches a backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, Sequence, runtime_checkable

import numpy as np

from scenecomplete.model import CameraIntrinsics, ObjectPrompt, Pose, RGBDFrame

if TYPE_CHECKING:
    import trimesh


@dataclass(frozen=True, eq=False)
class SceneContext:
    """What every per-object stage may know about the whole frame.

    Attributes:
        frame: the observation.
        table_plane: ``(4,)`` plane ``n . x + d = 0`` in the camera frame, normal towards the
            camera side (up), or None when no table was found.
        masks: ``(K, H, W)`` bool visible masks of all K segmented objects, in object order.
        prompts: the K objects' text prompts, in the same order (a text-guided inpainter
            or generator conditions on them).
    """

    frame: RGBDFrame
    table_plane: np.ndarray | None
    masks: np.ndarray
    prompts: tuple[ObjectPrompt, ...] = ()


@dataclass(frozen=True, eq=False)
class Segment:
    """One object found by the segmenter: visible mask ``(H, W)`` bool, its prompt, a confidence."""

    mask: np.ndarray
    prompt: ObjectPrompt
    score: float


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The segment stage's output: objects (non-overlapping masks) and the table plane."""

    segments: list[Segment]
    table_plane: np.ndarray | None
    message: str = ""


@dataclass(frozen=True, eq=False)
class AmodalView:
    """An object's completed appearance: the amodal mask and the object alone on white.

    Attributes:
        mask: ``(H, W)`` bool, the visible mask extended into the occluded region.
        rgb: ``(H, W, 3)`` uint8, the object's pixels (observed or inpainted) on white.
        crop: ``(x0, y0, x1, y1)`` the enlarged box the inpainter worked in.
    """

    mask: np.ndarray
    rgb: np.ndarray
    crop: tuple[int, int, int, int]


@dataclass(frozen=True, eq=False)
class GenerationInput:
    """Everything an image-to-3D or geometric generator may use for one object.

    Attributes:
        object_index: index of the object in the scene.
        context: the frame, table plane and every object's visible mask.
        amodal: this object's amodal view (from the inpaint stage).
        points: ``(N, 3)`` camera-frame partial point cloud of the object, metres.
    """

    object_index: int
    context: SceneContext
    amodal: AmodalView
    points: np.ndarray

    @property
    def visible_mask(self) -> np.ndarray:
        return self.context.masks[self.object_index]


@dataclass(frozen=True, eq=False)
class GeneratedShape:
    """A generator's result: a closed mesh in the generator's frame and its default view.

    Attributes:
        mesh: the shape in the generator's frame (arbitrary scale unless ``metric``).
        view_pose: camera-from-mesh transform of the generator's default view, i.e. where a
            camera must be to see the mesh as the input image shows it. For a metric generator
            working in the observing camera's frame this is the identity.
        view_intrinsics: the default view's camera (for rendering it to match descriptors).
        metric: whether the mesh is already at metric scale.
    """

    mesh: "trimesh.Trimesh"
    view_pose: Pose
    view_intrinsics: CameraIntrinsics
    metric: bool


@dataclass(frozen=True)
class Registration:
    """Object-to-camera pose of a metric mesh, with how well it explains the partial cloud.

    ``fitness`` is the fraction of observed points with a mesh point within the inlier
    distance; ``rmse`` is the inlier RMS distance, metres.
    """

    pose: Pose
    fitness: float
    rmse: float


@dataclass(frozen=True, eq=False)
class Candidate:
    """One placed hypothesis for one object, as the selector sees it."""

    object_index: int
    hypothesis_index: int
    mesh_in_camera: "trimesh.Trimesh"
    registration: Registration


@dataclass(frozen=True)
class SceneSample:
    """One complete scene drawn from the selector's posterior: object -> hypothesis index."""

    choice: dict[int, int]
    score: float
    weight: float


@dataclass(frozen=True)
class Selection:
    """The selector's decision: per object, hypothesis indices best first, with their scores.

    ``weights`` holds each hypothesis's posterior weight (those of one object sum to 1) and
    ``samples`` the complete scenes drawn jointly, the selected (top-1) scene first; a selector
    that does not sample gives the top-1 scene alone.
    """

    ranking: dict[int, list[int]]
    scores: dict[tuple[int, int], float]
    terms: dict[tuple[int, int], dict[str, float]] = field(default_factory=dict)
    weights: dict[tuple[int, int], float] = field(default_factory=dict)
    samples: tuple[SceneSample, ...] = ()


@runtime_checkable
class Enumerator(Protocol):
    def enumerate(self, frame: RGBDFrame) -> list[ObjectPrompt]:
        """Short text prompts, one per object the backend sees ("red box")."""


@runtime_checkable
class Segmenter(Protocol):
    def segment(self, frame: RGBDFrame, prompts: Sequence[ObjectPrompt]) -> Segmentation:
        """Non-overlapping visible masks, one per object, and the table plane."""


@runtime_checkable
class Inpainter(Protocol):
    def inpaint(self, context: SceneContext, object_index: int, seed: int) -> AmodalView:
        """The object's amodal mask and appearance; seeds give different plausible completions."""


@runtime_checkable
class Generator(Protocol):
    def generate(self, request: GenerationInput, seed: int) -> GeneratedShape:
        """A closed mesh of the whole object, unseen parts included."""


@runtime_checkable
class Scaler(Protocol):
    def scale(self, request: GenerationInput, shape: GeneratedShape) -> float:
        """Factor that takes the generated mesh to metres (≈1 for a metric generator)."""


@runtime_checkable
class Registrar(Protocol):
    def register(self, request: GenerationInput, mesh: "trimesh.Trimesh", initial: Pose) -> Registration:
        """Pose of the metric mesh (object frame) in the camera frame."""


@runtime_checkable
class Selector(Protocol):
    def select(self, context: SceneContext, candidates: Sequence[Candidate]) -> Selection:
        """Rank each object's hypotheses jointly across objects."""
