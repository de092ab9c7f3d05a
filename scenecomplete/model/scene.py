"""The scene manifest: the one document that names every artifact of a reconstructed scene."""

from __future__ import annotations

from datetime import datetime, timezone
from enum import Enum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.model.artifacts import ArtifactRef
from scenecomplete.model.frame import FrameRef
from scenecomplete.model.objects import PlacedObject, Provenance


class SceneStatus(str, Enum):
    """How a scene's processing ended."""

    COMPLETE = "complete"
    EMPTY = "empty"  # the pipeline ran and found nothing on the table
    FAILED = "failed"


class StageTiming(BaseModel):
    """Wall time spent in one stage for one scene (summed over objects and seeds)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stage: str
    seconds: float = Field(ge=0.0)
    calls: int = Field(default=1, ge=0)


class SceneFailure(BaseModel):
    """Where and why a scene failed, as far as it is known (a failed manifest carries one)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stage: str | None = Field(default=None, description="The step that raised: read, ingest, a stage name, or export.")
    object_index: int | None = Field(default=None, description="The object that step worked on, if it was per object.")
    seed: int | None = Field(default=None, description="The hypothesis seed that step worked on, if any.")
    error: str = Field(description="The exception's type, e.g. 'InputError' or 'ZeroDivisionError'.")
    message: str = Field(description="The exception's message, one line.")
    expected: bool = Field(
        default=True, description="False when the error is not one the library raises on purpose (likely a bug)."
    )
    traceback: str = Field(default="", description="The traceback of an unexpected error, for a bug report.")


class SceneManifest(BaseModel):
    """Committed last: a scene's result exists exactly when its manifest does."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    schema_version: int = Field(default=2, description="2: files under a version folder; 1: in the scene folder.")
    scene_id: str
    version: str | None = Field(
        default=None,
        description="Version folder scenes/<scene_id>/v/<version>/ that holds every file named here; "
        "None for a failed scene (no files) and for schema 1.",
    )
    status: SceneStatus
    frame: FrameRef | None = None
    profile: str = Field(description="Profile name, or 'custom' for a mix of backends.")
    stages: dict[str, Provenance] = Field(
        default_factory=dict, description="Backend, version and parameters used per stage."
    )
    objects: tuple[PlacedObject, ...] = ()
    files: dict[str, ArtifactRef] = Field(
        default_factory=dict,
        description="Scene-level files by role: 'scene_glb', 'poses', 'preview', 'mesh/<index>', ...",
    )
    timings: tuple[StageTiming, ...] = ()
    message: str = Field(default="", description="Why a scene is empty or failed; warnings.")
    metrics: dict[str, Any] = Field(default_factory=dict, description="Evaluation metrics, if any.")
    failure: SceneFailure | None = Field(default=None, description="A failed scene's stage, object, seed and error.")
    created_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))
