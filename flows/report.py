"""What an operator sees of a dataset run: live progress, failures with reasons, previews.

While the run goes on, :class:`LiveReport` keeps two artifacts of the flow run up to date, at
most every ``interval`` seconds: a progress bar (``<kind>-progress``) and a page
(``<kind>-live``) with the counts so far, the failures with their reasons, and the newest
previews as small JPEG thumbnails embedded in the page itself (a browser cannot open the
store's ``s3://`` URLs; a few kB of data URI it can). At the end, :func:`publish` writes the
dataset table, the failures table and the stage account, and the summary as JSON in the store.
"""

from __future__ import annotations

import base64
import time
from collections import deque
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any
from uuid import UUID

from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from scenecomplete.errors import SceneCompleteError
from scenecomplete.pipeline import steps
from scenecomplete.storage import ArtifactStore

if TYPE_CHECKING:
    from flows.dataset import DatasetSummary, SceneOutcome

THUMBNAIL_WIDTH = 160
THUMBNAILS = 6
FAILURES_SHOWN = 50
TABLE_ROWS = 2000
"""Rows of the dataset table artifact: the scenes this run computed or failed first; the JSON
summary in the store has every scene."""


def thumbnail(store: ArtifactStore, key: str, width: int = THUMBNAIL_WIDTH) -> str:
    """A preview image in the store as a small JPEG data URI ('' when it cannot be read)."""
    import cv2
    import numpy as np

    try:
        data = store.get_bytes(key)
    except (OSError, SceneCompleteError):
        return ""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        return ""
    height = max(1, round(image.shape[0] * width / image.shape[1]))
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 70])
    return "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode() if ok else ""


class LiveReport:
    """Progress, failures and thumbnails of a running dataset, updated as scenes finish."""

    def __init__(self, kind: str, title: str, total: int, store: ArtifactStore, interval: float = 5.0) -> None:
        self.kind, self.title, self.total, self.store, self.interval = kind, title, total, store, interval
        self.counts: dict[str, int] = {}
        self.failures: list[tuple[str, str]] = []
        self.previews: deque[tuple[str, str]] = deque(maxlen=THUMBNAILS)
        self._thumbnails: dict[str, str] = {}
        self._flushed = 0.0
        self._progress = create_progress_artifact(0.0, key=f"{kind}-progress", description=self._line())
        self._page = create_markdown_artifact(key=f"{kind}-live", markdown=self.markdown(), description=title)

    @property
    def done(self) -> int:
        return sum(self.counts.values())

    def add(self, outcome: SceneOutcome) -> None:
        self.counts[outcome.status] = self.counts.get(outcome.status, 0) + 1
        if outcome.status == "failed":
            self.failures.append((outcome.scene_id, outcome.message))
        elif outcome.preview_key and outcome.status != "skipped":
            self.previews.append((outcome.scene_id, outcome.preview_key))
        if time.monotonic() - self._flushed >= self.interval:
            self.flush()

    def flush(self) -> None:
        """Write both artifacts now (a failing update is not the run's failure: it only shows it)."""
        from prefect import get_client
        from prefect.client.schemas.actions import ArtifactUpdate

        self._flushed = time.monotonic()
        progress = 100.0 * self.done / self.total if self.total else 100.0
        # Prefect's create_* give coroutines only in async code; the report is written from sync code.
        assert isinstance(self._progress, UUID) and isinstance(self._page, UUID)
        update_progress_artifact(self._progress, progress, description=self._line())
        with get_client(sync_client=True) as client:
            client.update_artifact(self._page, ArtifactUpdate(data=self.markdown()))

    def _line(self) -> str:
        parts = ", ".join(f"{n} {status}" for status, n in sorted(self.counts.items()))
        return f"{self.done} of {self.total} scenes" + (f": {parts}" if parts else "")

    def markdown(self) -> str:
        lines = [f"# {self.title}", "", f"**{self._line()}** (updated {datetime.now(UTC):%H:%M:%S} UTC)", ""]
        if self.previews:
            lines += ["## Newest previews", ""]
            for scene_id, key in reversed(self.previews):
                uri = self._thumbnails.get(key)
                if uri is None:
                    uri = self._thumbnails[key] = thumbnail(self.store, key)
                lines.append(f"![{scene_id}]({uri}) " if uri else f"{scene_id} (preview unreadable) ")
            self._thumbnails = {k: v for k, v in self._thumbnails.items() if k in {key for _, key in self.previews}}
            lines += ["", " · ".join(scene_id for scene_id, _ in reversed(self.previews)), ""]
        if self.failures:
            lines += [f"## Failed scenes ({len(self.failures)})", "", "| scene | reason |", "|---|---|"]
            lines += [f"| {s} | {_cell(reason)} |" for s, reason in self.failures[:FAILURES_SHOWN]]
            if len(self.failures) > FAILURES_SHOWN:
                lines.append(f"| … | {len(self.failures) - FAILURES_SHOWN} more in the failures table at the end |")
        return "\n".join(lines)


def _cell(text: str) -> str:
    return text.replace("|", "/").replace("\n", " ")[:300]


# ---------------------------------------------------------------------------- at the end


def publish(
    summary: DatasetSummary,
    store: ArtifactStore,
    kind: str,
    metrics: Mapping[str, Mapping[str, Any]] | None = None,
    document: Mapping[str, Any] | None = None,
) -> str:
    """The dataset table, the failures and the stage account as Prefect artifacts, and the summary
    as JSON in the store.

    Args:
        kind: names the artifacts (``<kind>-summary``, ``<kind>-failures``, ``<kind>-stages``) and the JSON file.
        metrics: per scene id, extra columns (an evaluation's scores).
        document: extra entries of the JSON file.

    Returns:
        The URL of the JSON summary.
    """
    metrics = metrics or {}
    # Skipped scenes only make the table long: the summary line counts them.
    shown = [o for o in summary.outcomes if o.status != "skipped" or o.scene_id in metrics][:TABLE_ROWS]
    create_table_artifact(
        key=f"{kind}-summary",
        table=[_row(outcome, metrics.get(outcome.scene_id, {})) for outcome in shown],
        description=f"{summary.dataset_url} → {summary.out_url}: {summary.message()}",
    )
    failed = [o for o in summary.outcomes if o.status == "failed"]
    if failed:
        create_table_artifact(
            key=f"{kind}-failures",
            table=[_failure_row(o) for o in failed],
            description=f"{len(failed)} failed scene(s) of {summary.total}, with where and why",
        )
    create_markdown_artifact(key=f"{kind}-stages", markdown=stage_markdown(summary), description="Work per stage")
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    key = f"runs/{kind}-{stamp}.json"
    store.put_json(key, {**summary.model_dump(mode="json"), **dict(document or {})})
    return store.uri(key)


def stage_markdown(summary: DatasetSummary) -> str:
    lines = [
        f"# {summary.message()}",
        "",
        (
            f"{summary.seconds:.1f} s wall, {summary.compute_seconds:.1f} s of step compute "
            f"({summary.failed_attempt_seconds:.1f} s of it in tries that failed and were retried); "
            f"{100 * summary.computed_fraction:.1f}% of the step calls the scenes need were computed in this run "
            "(the rest were read from the artifact store or skipped)."
        ),
    ]
    if summary.resumes:
        lines += ["", f"Resumes {summary.resumes}."]
    lines += ["", "| stage | computed | needed | compute seconds |", "|---|---|---|---|"]
    lines += [f"| {s} | {c.computed} | {c.total} | {c.seconds:.2f} |" for s, c in summary.stages.items() if c.total or c.computed]
    failed = [o for o in summary.outcomes if o.status == "failed"]
    if failed:
        lines += ["", "## Failed scenes", "", "| scene | reason |", "|---|---|"]
        lines += [f"| {o.scene_id} | {_cell(o.message)} |" for o in failed[:FAILURES_SHOWN]]
    return "\n".join(lines)


def _row(outcome: SceneOutcome, extra: Mapping[str, Any]) -> dict[str, Any]:
    computed = ", ".join(f"{s} {c.computed}" for s, c in outcome.stages.items() if c.computed)
    return {
        "scene": outcome.scene_id,
        "status": outcome.status,
        "objects": outcome.objects,
        "compute_s": round(outcome.compute_seconds, 2),
        "wall_s": round(outcome.wall_seconds, 2),
        "queued_s": round(max(0.0, outcome.wall_seconds - outcome.run_seconds), 2),
        "attempts": outcome.attempts,
        **{f"{s}_s": round(outcome.stages[s].seconds, 2) for s in steps.stage_names() if s in outcome.stages},
        "computed": computed or "-",
        **extra,
        "preview": outcome.preview,
        "message": outcome.message,
    }


def _failure_row(outcome: SceneOutcome) -> dict[str, Any]:
    failure = outcome.failure
    return {
        "scene": outcome.scene_id,
        "stage": (failure.stage if failure else None) or "-",
        "object": failure.object_index if failure and failure.object_index is not None else "-",
        "seed": failure.seed if failure and failure.seed is not None else "-",
        "error": failure.error if failure else "-",
        "reason": outcome.message,
        "attempts": outcome.attempts,
        "record": outcome.record,
    }
