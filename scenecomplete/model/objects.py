"""Per-object records produced by the stages, from a text prompt to a placed mesh."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.model.artifacts import ArtifactRef
from scenecomplete.model.pose import Pose


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ObjectPrompt(_Frozen):
    """A short text naming one object, as the enumerate stage produced it ("red box")."""

    text: str = Field(min_length=1, description="Generic name and colour, e.g. 'yellow mustard bottle'.")
    score: float = Field(default=1.0, ge=0.0, le=1.0, description="Confidence of the enumerator.")


class ObjectMask(_Frozen):
    """One segmented object: its visible mask in the image and how sure the segmenter is."""

    object_index: int = Field(ge=0, description="Index of the object within its scene.")
    prompt: ObjectPrompt
    mask: ArtifactRef = Field(description="(H, W) binary PNG of the visible pixels.")
    score: float = Field(ge=0.0, le=1.0, description="Segmenter confidence.")
    bbox: tuple[int, int, int, int] = Field(description="x0, y0, x1, y1 (exclusive) in pixels.")
    area: int = Field(ge=0, description="Visible pixel count.")


class ObjectView(_Frozen):
    """Everything later stages need about one object's observation."""

    object_index: int = Field(ge=0)
    mask: ObjectMask
    points: ArtifactRef = Field(description="(N, 3) float32 partial point cloud, camera frame, NPY.")
    amodal_mask: ArtifactRef | None = Field(default=None, description="Completed silhouette PNG.")
    amodal_rgb: ArtifactRef | None = Field(default=None, description="Inpainted object image PNG.")


class Provenance(_Frozen):
    """What produced an artifact: enough to reproduce it and to derive its key."""

    stage: str = Field(description="Stage name: enumerate, segment, inpaint, generate, scale, register, select.")
    backend: str = Field(description="Backend name in the registry.")
    version: str = Field(description="Backend version, including a weights digest where there are weights.")
    params: dict[str, Any] = Field(default_factory=dict, description="Parameters that change the output.")
    seed: int | None = Field(default=None, description="Random seed of a generative stage.")
    inputs: tuple[str, ...] = Field(default=(), description="Content hashes of the inputs.")


class MeshHypothesis(_Frozen):
    """One candidate mesh for one object, with where it came from and how well it explains the view."""

    object_index: int = Field(ge=0)
    mesh: ArtifactRef = Field(description="Closed mesh in its object frame, metres, PLY.")
    provenance: Provenance
    pose: Pose | None = Field(default=None, description="Object-to-camera pose once registered.")
    scale: float = Field(default=1.0, gt=0.0, description="Metric scale applied to the generator's mesh.")
    score: float | None = Field(default=None, description="Selection score (higher is better).")
    score_terms: dict[str, float] = Field(default_factory=dict, description="The terms the score sums.")
    watertight: bool = Field(default=False)


class PlacedObject(_Frozen):
    """The chosen reconstruction of one object and the ranked alternatives considered."""

    object_index: int = Field(ge=0)
    prompt: ObjectPrompt
    mask: ObjectMask
    mesh: ArtifactRef = Field(description="Chosen mesh, object frame, metres.")
    pose: Pose
    hypotheses: tuple[MeshHypothesis, ...] = Field(
        default=(), description="Every hypothesis considered, best first."
    )
