"""The tiny executor interface the scene graph is written against.

``submit`` starts a step and returns a handle; handles may be passed as arguments to later
``submit`` calls (the executor resolves them, Prefect turns them into dependencies); ``result``
waits for one. The in-process executor runs steps in this process: one at a time, or on a
small thread pool so that a scene's independent objects and seeds overlap.

``budget`` (the frame's deadline) is handed to the step as a keyword, not checked here: the
step checks it when it is about to compute, which on a pool or under Prefect is long after
``submit`` returned (the graph submits a whole scene at once).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol

from scenecomplete.pipeline.budget import FrameBudget


class Executor(Protocol):
    def submit(
        self, stage: str, fn: Callable[..., Any], *args: Any, label: str, budget: FrameBudget | None = None
    ) -> Any:
        """Run ``fn(*args, budget=budget)`` as the step ``stage``; ``label`` names the work (scene, object, seed)."""

    def result(self, handle: Any) -> Any:
        """Wait for a handle and return its value (re-raising the step's exception)."""


def _resolve(value: Any) -> Any:
    if isinstance(value, Future):
        return value.result()
    if isinstance(value, list):
        return [_resolve(v) for v in value]
    return value


class InProcessExecutor:
    """Runs steps in this process.

    With ``workers=1`` each step runs at once in the calling thread. With more, steps run on a
    thread pool; the graph submits in dependency order and the pool is first-in first-out, so a
    step only ever waits on steps that started before it (no deadlock). The heavy parts of the
    classical backends (Open3D, Embree, OpenCV, BLAS) release the GIL.
    """

    def __init__(self, workers: int = 1) -> None:
        self.workers = workers
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="scene-step") if workers > 1 else None

    def submit(
        self, stage: str, fn: Callable[..., Any], *args: Any, label: str, budget: FrameBudget | None = None
    ) -> Any:
        if self._pool is None:
            return fn(*args, budget=budget)
        return self._pool.submit(lambda: fn(*(_resolve(a) for a in args), budget=budget))

    def result(self, handle: Any) -> Any:
        return _resolve(handle)

    def close(self, cancel: bool = False) -> None:
        """Wait for the pool; ``cancel`` drops the steps that have not started (the scene failed)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self) -> "InProcessExecutor":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        # A failed scene (its budget ran out, a step raised) needs none of its queued steps:
        # they would only fail on their inputs or on the deadline, one after another.
        self.close(cancel=exc_type is not None)
