"""The tiny executor interface the scene graph is written against.

``submit`` starts a step and returns a handle; handles may be passed as arguments to later
``submit`` calls (the executor resolves them, Prefect turns them into dependencies); ``result``
waits for one. The in-process executor runs steps in this process: one at a time, or on a
small thread pool so that a scene's independent objects and seeds overlap.

``budget`` (the frame's deadline) is handed to the step as a keyword, not checked here: the
step checks it when it is about to compute, which on a pool or under Prefect is long after
``submit`` returned (the graph submits a whole scene at once).

An exception a step raises is tagged with the step (stage, object, seed) before it leaves the
executor, so whoever records the scene's failure can say where it happened: on a pool, the
exception surfaces wherever a later step or the graph waits on it, far from where it began.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, Protocol

from scenecomplete.pipeline.budget import FrameBudget

STEP_ATTRIBUTE = "scenecomplete_step"


def note_step(error: BaseException, stage: str, object_index: int | None = None, seed: int | None = None) -> None:
    """Tag ``error`` with the step it came from, unless an earlier (inner) step already did."""
    if getattr(error, STEP_ATTRIBUTE, None) is None:
        try:
            setattr(error, STEP_ATTRIBUTE, {"stage": stage, "object_index": object_index, "seed": seed})
        except AttributeError:  # an exception type with __slots__ cannot carry it; the message still does
            pass


def step_of(error: BaseException) -> dict[str, Any]:
    """``{"stage", "object_index", "seed"}`` of the step that raised ``error`` (empty when unknown)."""
    return dict(getattr(error, STEP_ATTRIBUTE, None) or {})


@contextmanager
def failing_as(stage: str) -> Iterator[None]:
    """Tag any exception of the block as ``stage``'s (work outside the executor: reading, ingest, export)."""
    try:
        yield
    except Exception as error:
        note_step(error, stage)
        raise


class Executor(Protocol):
    def submit(
        self,
        stage: str,
        fn: Callable[..., Any],
        store: Any,
        config: Any,
        *inputs: Any,
        label: str,
        budget: FrameBudget | None = None,
        object_index: int | None = None,
        seed: int | None = None,
    ) -> Any:
        """Run ``fn(store, config, *inputs, budget=budget)`` as the step ``stage`` (a row of the
        step table); ``label`` names the work (scene, object, seed) for people, ``object_index``
        and ``seed`` for a failure record."""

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
        self,
        stage: str,
        fn: Callable[..., Any],
        store: Any,
        config: Any,
        *inputs: Any,
        label: str,
        budget: FrameBudget | None = None,
        object_index: int | None = None,
        seed: int | None = None,
    ) -> Any:
        def run() -> Any:
            try:
                # An input's exception passes through here already tagged with its own step.
                return fn(store, config, *(_resolve(a) for a in inputs), budget=budget)
            except Exception as error:
                note_step(error, stage, object_index, seed)
                raise

        if self._pool is None:
            return run()
        return self._pool.submit(run)

    def result(self, handle: Any) -> Any:
        return _resolve(handle)

    def close(self, cancel: bool = False, wait: bool = True) -> None:
        """Wait for the pool; ``cancel`` drops the steps that have not started (the scene failed);
        ``wait=False`` returns without waiting for the steps that are running."""
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=cancel)

    def __enter__(self) -> "InProcessExecutor":
        return self

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        # A failed scene (its budget ran out, a step raised) needs none of its queued steps:
        # they would only fail on their inputs or on the deadline, one after another. On Ctrl-C
        # the user is waiting: the running steps (threads cannot be stopped) finish on their own
        # and store their results for a rerun, while the caller reports and exits.
        interrupted = exc_type is not None and not issubclass(exc_type, Exception)
        self.close(cancel=exc_type is not None, wait=not interrupted)
