"""A frame's time budget: a deadline every step checks before it computes anything.

Python cannot stop a running thread, so the budget is enforced between steps: a step that would
compute (its result is not in the store) first checks the deadline and raises
:class:`~scenecomplete.errors.BudgetExceeded` instead of starting. The step that is running
when the deadline passes finishes and is stored, so a rerun with a larger budget resumes from
it. The check lives in the step itself rather than in an executor so that it holds wherever the
step runs: in this thread, on a thread pool that queued it long ago, or as a Prefect task on
another machine (the deadline is wall-clock time, which machines share; a monotonic clock is
not comparable across processes).
"""

from __future__ import annotations

import time

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.errors import BudgetExceeded


class FrameBudget(BaseModel):
    """The deadline of one scene, and where in the scene a step is (for the message)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scene_id: str
    seconds: float = Field(gt=0.0, description="The budget, from the moment the frame's work started.")
    started_at: float = Field(description="Wall-clock start (time.time()).")
    where: str = Field(default="", description="Which part of the scene the step works on: 'object 4 of 13, seed 2 of 4'.")

    @classmethod
    def start(cls, scene_id: str, seconds: float | None, started_at: float | None = None) -> FrameBudget | None:
        """A budget starting now (or at ``started_at``); None when ``seconds`` is None (no budget)."""
        if seconds is None:
            return None
        return cls(scene_id=scene_id, seconds=seconds, started_at=time.time() if started_at is None else started_at)

    def at(self, where: str) -> FrameBudget:
        """The same deadline, for a step that works on ``where``."""
        return self.model_copy(update={"where": where})

    def elapsed(self) -> float:
        return max(0.0, time.time() - self.started_at)

    def check(self, stage: str) -> None:
        """Raise :class:`BudgetExceeded` if the deadline has passed; ``stage`` is what would start."""
        elapsed = self.elapsed()
        if elapsed <= self.seconds:
            return
        place = f"{stage} ({self.where})" if self.where else stage
        raise BudgetExceeded(
            self.scene_id,
            f"exceeded the frame budget of {_seconds(self.seconds)} s after {_seconds(elapsed)} s, in {place}; "
            "raise it with --set frame_budget_s=... (null: no budget)",
        )


def _seconds(value: float) -> str:
    """Whole seconds for budgets people set (300 s), three digits below 10 s (a test's 0.5 s)."""
    return f"{value:.0f}" if value >= 10 else f"{value:.3g}"
