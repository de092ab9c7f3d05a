"""The tiny executor interface the scene graph is written against.

``submit`` starts a step and returns a handle; handles may be passed as arguments to later
``submit`` calls (the executor resolves them, Prefect turns them into dependencies); ``result``
waits for one. The in-process executor runs each step at once, in this thread, timing it.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any, Protocol


class Executor(Protocol):
    def submit(self, stage: str, fn: Callable[..., Any], *args: Any, label: str) -> Any:
        """Run ``fn(*args)`` as the step ``stage``; ``label`` names the work (scene, object, seed)."""

    def result(self, handle: Any) -> Any:
        """Wait for a handle and return its value (re-raising the step's exception)."""


class InProcessExecutor:
    """Runs steps immediately in the calling thread; records wall time per stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def submit(self, stage: str, fn: Callable[..., Any], *args: Any, label: str) -> Any:
        started = time.perf_counter()
        value = fn(*args)
        self.seconds[stage] += time.perf_counter() - started
        self.calls[stage] += 1
        return value

    def result(self, handle: Any) -> Any:
        return handle
