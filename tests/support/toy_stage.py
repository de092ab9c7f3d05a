"""A toy stage added the way a real one is: one row of the step table, its step function and a
backend. ``inspect`` runs per hypothesis after scale and counts the object's observed points;
nothing downstream reads it, so adding it must change no other stage's work."""

from __future__ import annotations

from typing import Any, ClassVar

from scenecomplete.model import FrameRef
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.budget import FrameBudget
from scenecomplete.pipeline.results import InpaintResult, ScaleResult, SegmentResult, StepResult
from scenecomplete.pipeline.table import DigestKey, Step
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.storage import ArtifactStore


class InspectResult(StepResult):
    object_index: int
    seed: int
    points: int


class PointCounter:
    def count(self, request: Any) -> int:
        return int(len(request.points))


class InspectConfig(BackendConfig):
    stage: ClassVar[str] = "inspect"
    name: ClassVar[str] = "toy"
    version: ClassVar[str] = "1"

    def build(self) -> PointCounter:
        return PointCounter()


def inspect_shape(
    store: ArtifactStore,
    config: BackendConfig,
    frame_ref: FrameRef,
    segmentation: SegmentResult,
    inpainted: InpaintResult,
    scaled: ScaleResult,
    *,
    budget: FrameBudget | None = None,
) -> InspectResult:
    def compute(digest: str, key: Any) -> InspectResult:
        request = steps.load_generation_input(store, frame_ref, segmentation, inpainted)
        count = steps.backend(config).count(request)
        return InspectResult(digest=digest, object_index=scaled.object_index, seed=scaled.seed, points=count)

    return steps.run_cached(store, config, (frame_ref, segmentation, inpainted, scaled), InspectResult, compute, budget)


INSPECT = Step(
    "inspect", inspect_shape, InspectResult, "inspected", ("frame_ref", "segmentation", "inpainted", "scaled"),
    key=(DigestKey("scaled"),), seed="scaled", per="hypothesis",
)  # fmt: skip


def with_inspect(rows: tuple[Step, ...]) -> tuple[Step, ...]:
    """The table with the toy row before register."""
    at = [row.stage for row in rows].index("register")
    return (*rows[:at], INSPECT, *rows[at:])
