"""The data model passed between stages: small, frozen, JSON-serialisable pydantic models.

Arrays never travel in these models; they live in the artifact store and are named by an
:class:`ArtifactRef`. The in-memory :class:`RGBDFrame` is the one exception: it is what a reader
yields and what a stage computes on, and it is never passed between processes.
"""

from scenecomplete.model.artifacts import ArtifactRef
from scenecomplete.model.camera import CameraIntrinsics
from scenecomplete.model.frame import FrameRef, GroundTruth, GroundTruthObject, RGBDFrame, SceneSample
from scenecomplete.model.objects import (
    MeshHypothesis,
    ObjectMask,
    ObjectPrompt,
    ObjectView,
    PlacedObject,
    Provenance,
)
from scenecomplete.model.pose import Pose
from scenecomplete.model.scene import SceneFailure, SceneManifest, SceneStatus, StageTiming

__all__ = [
    "ArtifactRef",
    "CameraIntrinsics",
    "FrameRef",
    "GroundTruth",
    "GroundTruthObject",
    "MeshHypothesis",
    "ObjectMask",
    "ObjectPrompt",
    "ObjectView",
    "PlacedObject",
    "Pose",
    "Provenance",
    "RGBDFrame",
    "SceneFailure",
    "SceneManifest",
    "SceneSample",
    "SceneStatus",
    "StageTiming",
]
