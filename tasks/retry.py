"""Which failures are worth a retry.

Bad input fails at once (retrying cannot fix the data); storage I/O, timeouts, dropped
connections and GPU out-of-memory are transient and retried with backoff and jitter.
"""

from __future__ import annotations

from typing import Any

from scenecomplete.errors import BackendUnavailable, ConfigError, InputError, TransientError

RETRIES = 3
RETRY_DELAYS = [1.0, 4.0, 16.0]  # exponential, factor 4
RETRY_JITTER = 0.5


def is_transient(error: BaseException) -> bool:
    """True for failures that may pass on a second try."""
    if isinstance(error, (InputError, ConfigError, BackendUnavailable)):
        return False
    if isinstance(error, (TransientError, TimeoutError, ConnectionError)):
        return True
    if type(error).__name__ == "OutOfMemoryError":  # torch.cuda.OutOfMemoryError, without importing torch
        return True
    # s3fs/botocore wrap network failures in OSError subclasses; a missing local file is not transient.
    return isinstance(error, OSError) and not isinstance(error, (FileNotFoundError, IsADirectoryError, PermissionError))


def retry_if_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry only transient failures."""
    try:
        state.result()
    except BaseException as error:  # noqa: BLE001 - classify whatever the task raised
        return is_transient(error)
    return False
