"""What a backend needs on this machine, and whether it is there: the rows of ``scenecomplete doctor``.

A backend config answers :meth:`~scenecomplete.stages.registry.BackendConfig.checks` with one
:class:`Check` per thing it needs, each of one *aspect*:

- ``package``: an importable Python package (or a code clone), with its version;
- ``weights``: a model folder, where it was found and its content digest;
- ``device``: the device it runs on and, on CUDA, free memory against what the backend needs;
- ``endpoint``: a remote service (the VLM), reachable and authorised.

A check never raises for something missing: it says what is missing and what to do about it
(``fix``), so one call lists every problem at once, not just the first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from scenecomplete.errors import BackendUnavailable, ConfigError

NOT_IMPORTABLE = "not importable"
"""The ``detail`` of a failed package check (the doctor lists a backend's missing packages on one line)."""

Aspect = Literal["package", "weights", "device", "endpoint"]
ASPECTS: tuple[Aspect, ...] = ("package", "weights", "device", "endpoint")


@dataclass(frozen=True)
class Check:
    """One thing a backend needs, and what was found.

    Attributes:
        aspect: which column of the doctor's table it belongs to.
        what: the thing, in a few words (``"transformers"``, ``"Grounding DINO weights"``).
        ok: whether it is there and usable.
        detail: what was found (a version, a path and digest, free memory, an HTTP status).
        fix: what to do when it is not ok (an install command, where to put files).
    """

    aspect: Aspect
    what: str
    ok: bool
    detail: str = ""
    fix: str = ""


def probe(aspect: Aspect, what: str, found: Callable[[], str]) -> Check:
    """A check from a function that returns what it found, or raises because it is missing.

    A :class:`BackendUnavailable` or :class:`ConfigError` (the backends' own "missing" and
    "misconfigured" errors, which already say what to do) becomes a failed check whose ``fix``
    is the error's message.
    """
    try:
        return Check(aspect, what, True, found())
    except (BackendUnavailable, ConfigError) as error:
        return Check(aspect, what, False, "missing" if isinstance(error, BackendUnavailable) else "invalid", str(error))
