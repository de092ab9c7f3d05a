"""What each step returns: small, serialisable references (never arrays or meshes)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.model import ArtifactRef, CameraIntrinsics, ObjectMask, ObjectPrompt, Pose
from scenecomplete.simulation.report import SettleReport


class StepResult(BaseModel):
    """Common fields: the computation's digest, whether this call computed it, and its cost."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    digest: str = Field(description="Artifact digest of this computation (see storage.keys).")
    computed: bool = Field(default=True, description="False when the result came from the store.")
    seconds: float = Field(default=0.0, ge=0.0, description="Compute time when it was computed.")
    checksum: str = Field(
        default="",
        description="In result.json only: SHA-256 of the stored result without this field (see steps.result_checksum).",
    )


class EnumerateResult(StepResult):
    prompts: tuple[ObjectPrompt, ...]


class SegmentResult(StepResult):
    masks: tuple[ObjectMask, ...]
    table_plane: tuple[float, float, float, float] | None
    message: str = ""


class InpaintResult(StepResult):
    object_index: int
    seed: int
    amodal_mask: ArtifactRef
    amodal_rgb: ArtifactRef
    crop: tuple[int, int, int, int]


class GenerateResult(StepResult):
    object_index: int
    seed: int
    mesh: ArtifactRef = Field(description="Mesh in the generator's frame, PLY.")
    view_pose: Pose
    view_intrinsics: CameraIntrinsics
    metric: bool


class ScaleResult(StepResult):
    object_index: int
    seed: int
    scale: float = Field(gt=0.0)


class RegisterResult(StepResult):
    object_index: int
    seed: int
    mesh: ArtifactRef = Field(description="Metric mesh in its object frame (centred), PLY.")
    pose: Pose = Field(description="Object-to-camera pose.")
    fitness: float
    rmse: float
    watertight: bool


class SampledScene(BaseModel):
    """One complete scene drawn by selection: which seed each object takes, its score and weight."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    choice: dict[int, int] = Field(description="Object index -> the seed of its hypothesis.")
    score: float = Field(description="The scene score of this choice.")
    weight: float = Field(ge=0.0, le=1.0, description="Posterior weight, normalised over the drawn scenes.")


class SelectResult(StepResult):
    ranking: dict[int, tuple[int, ...]] = Field(description="Per object, seeds best first.")
    scores: dict[str, float] = Field(description="'<object>/<seed>' -> score.")
    terms: dict[str, dict[str, float]] = Field(default_factory=dict)
    samples: tuple[SampledScene, ...] = Field(
        default=(), description="Complete scenes drawn from the scene score, the selected one first."
    )


class SceneExport(BaseModel):
    """One object set exported for simulators: its files by path in the export and its settle check."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sample: int | None = Field(description="None: the selected (top-1) scene; k: selection's sample k.")
    files: dict[str, ArtifactRef] = Field(description="'scene.xml', 'scene.json', 'settle.json', 'urdf/…', 'meshes/…'.")
    report: SettleReport


class SimulateResult(StepResult):
    exports: tuple[SceneExport, ...] = Field(description="The top-1 scene first, then each drawn sample after the first.")
