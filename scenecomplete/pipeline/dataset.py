"""The one dataset loop: every scene is tried, a failing scene is recorded, the rest go on.

The command line (``scenecomplete run``), the Prefect dataset flow and the benchmarks all walk
a dataset through :func:`run_scenes`, so they share one failure rule:

* any exception a scene raises (an input error, a budget, or a bug such as a ``ZeroDivisionError``
  deep in a backend) ends that scene only. It becomes a :class:`~scenecomplete.model.SceneFailure`
  (stage, object, seed, error type, message; the traceback too when the error is not one the
  library raises on purpose), which the caller's recorder writes under OUT (a failed manifest,
  see :func:`store_recorder`), and the next scene starts;
* Ctrl-C is not a scene's failure: the loop stops at once and raises :class:`DatasetInterrupted`,
  which says which scenes were kept (committed) and which were not;
* a failure that cannot be recorded (OUT is not writable) stops the run with
  :class:`RecordingFailed`: going on would only fail every scene the same way, with no record.

How scenes are run (in this process one after another, or as Prefect futures in completion
order) is the caller's: the loop consumes ``(scene_id, attempt)`` pairs, where calling
``attempt()`` runs or waits for the scene and returns its result or raises.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import partial
from typing import Any

from scenecomplete.errors import BudgetExceeded, ConfigError, SceneCompleteError
from scenecomplete.model import SceneFailure, SceneManifest, SceneStatus
from scenecomplete.pipeline.executor import step_of

log = logging.getLogger(__name__)

Attempt = Callable[[], Any]
Recorder = Callable[[str, SceneFailure], str]
"""Writes a failed scene's record; returns where it is (a URL), or "" when nothing was written."""

KEPT = (SceneStatus.COMPLETE.value, SceneStatus.EMPTY.value)
TRACEBACK_FRAMES = 12


@dataclass(frozen=True)
class SceneResult:
    """How one scene of the loop ended."""

    scene_id: str
    status: str
    """complete, empty or failed (a manifest's status, or "complete" for a result that is not one)."""
    seconds: float = 0.0
    value: Any = None
    """What the scene's attempt returned (a manifest, a benchmark record); None when it failed."""
    failure: SceneFailure | None = None
    record: str = ""
    """Where the failure is recorded; "" when an earlier good result was kept instead."""

    @property
    def manifest(self) -> SceneManifest | None:
        return self.value if isinstance(self.value, SceneManifest) else None


@dataclass
class DatasetRun:
    """Every scene's result, in the order they finished."""

    results: list[SceneResult] = field(default_factory=list)

    @property
    def failed(self) -> list[SceneResult]:
        return [r for r in self.results if r.status == SceneStatus.FAILED.value]

    @property
    def kept(self) -> list[str]:
        """Scenes whose result was committed in this run (complete or empty)."""
        return [r.scene_id for r in self.results if r.status in KEPT]

    def summary(self) -> str:
        """``"5 scene(s): 3 complete, 1 empty, 1 failed"``."""
        counts: dict[str, int] = {}
        for result in self.results:
            counts[result.status] = counts.get(result.status, 0) + 1
        parts = ", ".join(f"{counts[s]} {s}" for s in ("complete", "empty", "failed") if s in counts)
        return f"{len(self.results)} scene(s)" + (f": {parts}" if parts else "")


class DatasetInterrupted(KeyboardInterrupt):
    """Ctrl-C during a dataset run: what was finished, what was running, what never started.

    A KeyboardInterrupt still, so that code which knows nothing of datasets stops as before.
    """

    def __init__(self, run: DatasetRun, running: str | None, unstarted: Sequence[str]) -> None:
        self.run = run
        self.running = running
        self.unstarted = list(unstarted)
        super().__init__(self.message())

    def message(self) -> str:
        kept = self.run.kept
        text = f"interrupted: kept {len(kept)} committed scene(s)"
        text += f" ({_names(kept)})" if kept else ""
        if self.running:
            text += f"; {self.running} was not committed"
        if self.unstarted:
            text += f"; {len(self.unstarted)} not started"
        return text + "; a rerun resumes from the stored steps"


@dataclass(frozen=True)
class Shard:
    """Part ``index`` of ``count`` of a dataset (``"i/N"``, 0 <= i < N): several runs or workers
    split one dataset, each scene in exactly one part.

    A scene's part is decided by a hash of its id, not its place in the list, so a scene added
    to the dataset later does not move the others between parts (a nightly run on a growing
    dataset keeps each shard's scenes where they were).
    """

    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, text: str | None) -> Shard:
        """``"i/N"`` as a shard (None or "" is the whole dataset, ``0/1``)."""
        if not text or not str(text).strip():
            return cls()
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
        if match is None:
            raise ConfigError(f"shard must be 'i/N' (e.g. 0/4), got {text!r}")
        index, count = int(match.group(1)), int(match.group(2))
        if count < 1 or index >= count:
            raise ConfigError(f"shard {text!r}: need 0 <= i < N")
        return cls(index, count)

    def __contains__(self, scene_id: object) -> bool:
        if self.count == 1:
            return True
        digest = hashlib.sha256(str(scene_id).encode()).digest()
        return int.from_bytes(digest[:8], "big") % self.count == self.index

    def select(self, scene_ids: Iterable[str]) -> list[str]:
        """The scenes of this part, in their order."""
        return [s for s in scene_ids if s in self]

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


class RecordingFailed(SceneCompleteError):
    """A scene failed and its failure could not be written: the output is not usable."""


def run_scenes(
    attempts: Iterable[tuple[str, Attempt]],
    record: Recorder,
    *,
    scene_ids: Sequence[str] = (),
    on_result: Callable[[SceneResult], None] | None = None,
    keep_values: bool = True,
) -> DatasetRun:
    """Try every scene; record each failure with ``record`` and go on.

    Args:
        attempts: ``(scene_id, attempt)`` pairs, consumed one at a time.
        record: writes a failed scene's record (see :func:`store_recorder`).
        scene_ids: every scene the run was asked for, to say which never started if interrupted.
        on_result: called with each scene's result as it ends (progress, console lines).
        keep_values: False keeps each result without its value once ``on_result`` has seen it,
            so memory stays flat over a large dataset (the run's results hold no manifests).

    Raises:
        DatasetInterrupted: on Ctrl-C.
        RecordingFailed: a failure could not be recorded.
    """
    run = DatasetRun()
    running: str | None = None
    try:
        for running, attempt in attempts:
            started = time.perf_counter()
            try:
                value = attempt()
            except Exception as error:  # noqa: BLE001 - the failure rule: any error costs its scene only
                failure = describe_failure(error)
                result = SceneResult(running, SceneStatus.FAILED.value, time.perf_counter() - started,
                                     failure=failure, record=_record(record, running, failure, error))
            else:
                result = _result(running, value, time.perf_counter() - started, record)
            run.results.append(result if keep_values else replace(result, value=None))
            running = None
            if on_result is not None:
                on_result(result)
    except KeyboardInterrupt as interrupt:
        done = {r.scene_id for r in run.results} | {running}
        raise DatasetInterrupted(run, running, [s for s in scene_ids if s not in done]) from interrupt
    return run


def in_process(scene_ids: Sequence[str], process: Callable[[str], Any]) -> Iterable[tuple[str, Attempt]]:
    """Attempts that run ``process(scene_id)`` here, one scene after another, in order."""
    for scene_id in scene_ids:
        yield scene_id, partial(process, scene_id)


def describe_failure(error: BaseException) -> SceneFailure:
    """Where ``error`` came from (as the executor tagged it) and what it says, on one line."""
    step = step_of(error)
    expected = isinstance(error, SceneCompleteError)
    # A budget's message starts with its scene ("scene x: ..."), which a record already names.
    text = error.problem if isinstance(error, BudgetExceeded) else str(error)
    return SceneFailure(
        stage=step.get("stage"),
        object_index=step.get("object_index"),
        seed=step.get("seed"),
        error=_type_name(error),
        message=one_line(text) or _type_name(error),
        expected=expected,
        traceback="" if expected else "".join(traceback.format_exception(error, limit=-TRACEBACK_FRAMES)),
    )


def failure_line(scene_id: str, failure: SceneFailure) -> str:
    """``scene <id> failed in <stage> (object i, seed s): <reason>``: one line for a console or log."""
    where = ""
    # A budget names its stage and place in its own message.
    if failure.stage and failure.error != BudgetExceeded.__name__:
        where = f" in {failure.stage}"
        if failure.object_index is not None:
            where += f" (object {failure.object_index}" + (f", seed {failure.seed})" if failure.seed is not None else ")")
    return f"scene {scene_id} failed{where}: {failure_reason(failure)}"


def failure_reason(failure: SceneFailure) -> str:
    """Why the scene failed. An error the library did not mean to raise is named by its type,
    since its message alone ("division by zero") says little, and marked as a bug."""
    if failure.expected:
        return failure.message
    return f"{failure.error}: {failure.message} (an internal error; its traceback is in the scene's record)"


def store_recorder(store: Any, config: Any) -> Recorder:
    """Record failures as failed manifests in ``store`` (an :class:`~scenecomplete.storage.ArtifactStore`).

    An earlier good result of the scene is kept, not hidden by a failed rerun (see
    :func:`~scenecomplete.pipeline.export.commit_failure`); the run log still has the failure.
    """
    from scenecomplete.pipeline.export import commit_failure
    from scenecomplete.storage.store import MANIFEST_NAME

    def record(scene_id: str, failure: SceneFailure) -> str:
        if commit_failure(store, scene_id, config, failure_reason(failure), failure=failure) is None:
            return ""
        return store.uri(store.scene_key(scene_id, MANIFEST_NAME))

    return record


def write_run_log(store: Any, run: DatasetRun, kind: str, *, log: str = "") -> str:
    """Every scene's result, with each failure in full, as ``runs/<kind>-<time>.json`` in ``store``;
    ``log`` (the run's log text) beside it as ``.log``. Returns the JSON's URL.

    It holds the failures that no manifest holds (a rerun that failed beside an earlier good
    result) and the tracebacks of internal errors, in one place per run.
    """
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    key = f"runs/{kind}-{stamp}.json"
    document = {
        "summary": run.summary(),
        "scenes": [
            {
                "scene_id": r.scene_id,
                "status": r.status,
                "seconds": round(r.seconds, 3),
                "record": r.record,
                "failure": None if r.failure is None else r.failure.model_dump(mode="json"),
            }
            for r in run.results
        ],
    }
    if log:
        store.put_bytes(key.removesuffix(".json") + ".log", log.encode(), "text/plain")
    store.put_bytes(key, json.dumps(document, indent=1).encode(), "application/json")
    return store.uri(key)


def one_line(text: str, limit: int = 2000) -> str:
    """``text`` with its line breaks and runs of spaces collapsed (OpenCV's messages span lines)."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def _result(scene_id: str, value: Any, seconds: float, record: Recorder) -> SceneResult:
    if not isinstance(value, SceneManifest):
        return SceneResult(scene_id, SceneStatus.COMPLETE.value, seconds, value=value)
    if value.status is SceneStatus.FAILED:  # committed as failed without raising: already recorded
        failure = value.failure or SceneFailure(error="failed", message=value.message)
        return SceneResult(scene_id, SceneStatus.FAILED.value, seconds, value=value, failure=failure)
    return SceneResult(scene_id, value.status.value, seconds, value=value)


def _record(record: Recorder, scene_id: str, failure: SceneFailure, error: Exception) -> str:
    log.error("%s", failure_line(scene_id, failure))
    log.debug("scene %s failed", scene_id, exc_info=error)
    try:
        return record(scene_id, failure)
    except Exception as cause:  # noqa: BLE001 - any reason the output cannot take the record
        raise RecordingFailed(
            f"scene {scene_id} failed ({failure.message}) and its failure could not be recorded: "
            f"{_type_name(cause)}: {one_line(str(cause), 500)}"
        ) from cause


def _type_name(error: BaseException) -> str:
    kind = type(error)
    return kind.__qualname__ if kind.__module__ in ("builtins", "scenecomplete.errors") else f"{kind.__module__}.{kind.__qualname__}"


def _names(scene_ids: Sequence[str], shown: int = 10) -> str:
    head = ", ".join(scene_ids[:shown])
    return head + (f" and {len(scene_ids) - shown} more" if len(scene_ids) > shown else "")
