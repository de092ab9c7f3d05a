"""Which failures are worth a retry, and how long to wait between tries.

Bad input fails at once (retrying cannot fix the data), and so does a frame over its budget
(a retry would run out again; a rerun with a larger budget resumes from the stored steps); storage I/O, timeouts, dropped
connections and GPU out-of-memory are transient and retried with exponential backoff and jitter.

The backoff is 1 s, 4 s, 16 s (each stretched by up to 50% jitter, so workers that failed
together do not retry together). ``$SCENECOMPLETE_RETRY_DELAY_SCALE`` multiplies it — tests
that stop a storage server for a second set it to ~0.3 — and is read when a task is submitted,
not at import, so the production schedule is what every task carries unless a run says otherwise.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

from scenecomplete.errors import (
    BackendUnavailable,
    BudgetExceeded,
    ConfigError,
    InputError,
    TransientError,
)

RETRIES = 3
RETRY_DELAYS = (1.0, 4.0, 16.0)  # exponential, factor 4
RETRY_JITTER = 0.5
DELAY_SCALE_VARIABLE = "SCENECOMPLETE_RETRY_DELAY_SCALE"


def is_transient(error: BaseException) -> bool:
    """True for failures that may pass on a second try."""
    if isinstance(error, (InputError, ConfigError, BackendUnavailable, BudgetExceeded)):
        return False
    if isinstance(error, (TransientError, TimeoutError, ConnectionError)):
        return True
    if type(error).__name__ == "OutOfMemoryError":  # torch.cuda.OutOfMemoryError, without importing torch
        return True
    # s3fs/botocore wrap network failures in OSError subclasses; a missing local file is not transient.
    return isinstance(error, OSError) and not isinstance(error, (FileNotFoundError, IsADirectoryError, PermissionError))


def retry_if_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry only transient failures.

    Prefect consults it only while retries are left, and logs the retry itself at INFO; a retry
    means something outside went wrong (an outage, a GPU out of memory), so it is also logged
    here at WARNING, where a warnings filter still shows it.
    """
    try:
        state.result()
    except BaseException as error:  # noqa: BLE001 - classify whatever the task raised
        if not is_transient(error):
            return False
        _retry_logger().warning(
            "%s: transient failure on try %s of %s (%s: %s); retrying",
            getattr(task_run, "name", "task"), getattr(task_run, "run_count", "?"), RETRIES + 1,
            type(error).__name__, " ".join(str(error).split())[:300],
        )
        return True
    return False


def _retry_logger() -> logging.Logger | logging.LoggerAdapter:
    """The task run's logger (its lines reach the UI), or this module's outside a run."""
    try:
        from prefect import get_run_logger

        return get_run_logger()
    except Exception:  # noqa: BLE001 - MissingContextError, or no Prefect context at all
        return logging.getLogger(__name__)


def retry_delays(environ: Mapping[str, str] | None = None) -> list[float]:
    """The backoff schedule in seconds, scaled by ``$SCENECOMPLETE_RETRY_DELAY_SCALE`` if set."""
    env = os.environ if environ is None else environ
    text = (env.get(DELAY_SCALE_VARIABLE) or "").strip()
    if not text:
        return list(RETRY_DELAYS)
    try:
        scale = float(text)
    except ValueError:
        raise ConfigError(f"{DELAY_SCALE_VARIABLE} must be a number, got {text!r}") from None
    if not scale >= 0:
        raise ConfigError(f"{DELAY_SCALE_VARIABLE} must be >= 0, got {text!r}")
    return [delay * scale for delay in RETRY_DELAYS]


def retry_options(environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Keyword arguments for ``@task``/``Task.with_options``: the retry policy of every stage."""
    return {
        "retries": RETRIES,
        "retry_delay_seconds": retry_delays(environ),
        "retry_jitter_factor": RETRY_JITTER,
        "retry_condition_fn": retry_if_transient,
    }
