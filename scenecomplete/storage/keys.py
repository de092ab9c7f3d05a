"""Artifact keys derived from what produced the artifact.

The same inputs through the same model with the same parameters and seed give the same key, so
a rerun finds its result already stored; a change to one stage's backend or version changes the
keys of that stage and, through the input hashes, of everything downstream — never upstream.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import BaseModel

_COMPONENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
DIGEST_CHARS = 32  # 128 bits: collisions are not a practical concern at dataset scale.


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _normalise(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return _normalise(value.model_dump(mode="json"))
    if isinstance(value, Mapping):
        return {str(k): _normalise(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_normalise(v) for v in value]
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"parameter value {value} cannot be part of a key")
        # repr round-trips exactly; ints stored as floats keep one spelling ("1.0").
        return float(repr(value))
    if hasattr(value, "tolist"):  # numpy scalars and small arrays
        return _normalise(value.tolist())
    if value is None or isinstance(value, (str, int, bool)):
        return value
    raise TypeError(f"cannot derive a key from a value of type {type(value).__name__}")


def canonical_json(value: Any) -> str:
    """Deterministic JSON: sorted keys, no spaces, floats spelled one way."""
    return json.dumps(_normalise(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def artifact_digest(
    *,
    stage: str,
    backend: str,
    version: str,
    inputs: Iterable[str],
    params: Mapping[str, Any] | None = None,
    seed: int | None = None,
) -> str:
    """The digest identifying one computation of one stage.

    ``inputs`` are the content hashes of the artifacts the computation read, in a meaningful
    order (the order is part of the identity, e.g. "object mask" then "scene depth").
    """
    document = {
        "stage": stage,
        "backend": backend,
        "version": version,
        "inputs": list(inputs),
        "params": dict(params or {}),
        "seed": seed,
    }
    return hashlib.sha256(canonical_json(document).encode()).hexdigest()[:DIGEST_CHARS]


def artifact_key(stage: str, backend: str, digest: str, name: str) -> str:
    """``artifacts/<stage>/<backend>/<digest>/<name>``: readable and content-derived."""
    for label, component in (("stage", stage), ("backend", backend), ("digest", digest)):
        if not _COMPONENT.match(component):
            raise ValueError(f"{label} {component!r} is not a valid key component")
    check_relative_key(name)
    return f"artifacts/{stage}/{backend}/{digest}/{name}"


def check_relative_key(key: str) -> str:
    """A store key: relative, '/'-separated, no empty, '.' or '..' parts."""
    if not key or key.startswith("/") or "\\" in key:
        raise ValueError(f"invalid store key {key!r}")
    for part in key.split("/"):
        if part in ("", ".", "..") or not _COMPONENT.match(part):
            raise ValueError(f"invalid store key {key!r} (bad component {part!r})")
    return key
