"""The project's exception hierarchy.

Orchestration decides what to retry by class: :class:`InputError` (the data is wrong) fails at
once, :class:`TransientError` (storage I/O, timeouts, GPU memory) may be retried,
:class:`BudgetExceeded` (a frame ran out of its time or object budget) fails at once, and
:class:`BackendUnavailable` (a package or weights are missing) is a set-up problem to report.
"""

from __future__ import annotations

import os


class SceneCompleteError(Exception):
    """Base class of every error this library raises on purpose."""


class InputError(SceneCompleteError, ValueError):
    """An input is wrong: a missing or unreadable file, bad dtype, inconsistent sizes, ...

    The message always names the offending file (or field) and the problem, so a user can fix
    the data without reading a traceback.
    """

    def __init__(self, source: str | os.PathLike[str], problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


class LimitExceeded(InputError):
    """An input would cost more than a configured cap allows (image pixels, file bytes, voxels).

    Raised before the allocation it guards, so an oversized input fails with this message and
    never with a ``MemoryError``. The message names the cap's setting.
    """


class ConfigError(SceneCompleteError, ValueError):
    """A configuration value is invalid or names something that does not exist."""


class BackendUnavailable(SceneCompleteError, RuntimeError):
    """A backend cannot run here: a package or the model weights are missing.

    The message says what to install or where to put the weights; there is never a silent
    fallback to another backend.
    """


class BudgetExceeded(SceneCompleteError, RuntimeError):
    """A frame would cost more than its configured budget: its time ran out, or segmentation
    found more objects than a frame is allowed to have.

    Not transient: a retry under the same budget runs out again. The work already stored is kept,
    so a rerun with a larger budget resumes from it.
    """

    def __init__(self, scene_id: str, problem: str) -> None:
        self.scene_id = scene_id
        self.problem = problem
        super().__init__(f"scene {scene_id}: {problem}")


class TransientError(SceneCompleteError, RuntimeError):
    """A failure that may succeed on retry (storage I/O, timeouts, GPU out-of-memory)."""


class StorageError(TransientError):
    """Reading or writing the artifact store failed for a reason outside the data itself."""


class ArtifactCorrupted(StorageError):
    """A stored artifact's bytes are not what was recorded (changed, truncated, unparsable).

    A subclass of :class:`StorageError`, which callers already catch; a cached step result that
    raises it is recomputed rather than retried.
    """


class ArtifactNotFound(SceneCompleteError, KeyError):
    """An artifact key was asked for that the store does not hold."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable.
        return str(self.args[0]) if self.args else "artifact not found"
