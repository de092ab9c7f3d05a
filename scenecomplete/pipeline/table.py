"""What a row of the step table says, and how a step's identity is read from its inputs.

The rows themselves are ``pipeline.steps.STEPS``, beside the step functions they name. Every
part of the pipeline that has to know the stages reads them from there: the scene graph (what
to submit, in what order, per scene or per object and seed), the cache identity of a step call
(which of its inputs enter its digest), the Prefect tasks, the timings, and the flows' counts
of work per stage. Adding a stage is one row, its step function and a backend.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

from scenecomplete.model import FrameRef
from scenecomplete.pipeline.results import StepResult
from scenecomplete.storage import canonical_json


@dataclass(frozen=True)
class FrameKey:
    """The frame's content (RGB, depth, camera, ingest filter); ``as_read``: with the depth as read."""

    name: str
    as_read: bool = False

    def parts(self, inputs: Mapping[str, Any]) -> list[str]:
        ref: FrameRef = inputs[self.name]
        return segmentation_inputs(ref) if self.as_read else frame_inputs(ref)


@dataclass(frozen=True)
class DigestKey:
    """The digest of an earlier step's result, or of each of a list of them (in object, seed order)."""

    name: str

    def parts(self, inputs: Mapping[str, Any]) -> list[str]:
        value = inputs[self.name]
        if isinstance(value, StepResult):
            return [value.digest]
        ordered = sorted(value, key=lambda r: (r.object_index, r.seed))
        return [result.digest for result in ordered]


@dataclass(frozen=True)
class IndexKey:
    """A plain input, labelled: ``object:3``."""

    name: str
    label: str

    def parts(self, inputs: Mapping[str, Any]) -> list[str]:
        return [f"{self.label}:{inputs[self.name]}"]


KeyPart = FrameKey | DigestKey | IndexKey


@runtime_checkable
class _Seeded(Protocol):
    """A per-seed step result: a later step's seed comes from the one it consumes."""

    seed: int


@dataclass(frozen=True)
class Step:
    """One row of the step table."""

    stage: str
    """The stage whose backend this step runs (its config is ``PipelineConfig.stage(stage)``)."""
    run: Callable[..., StepResult]
    """The step function: ``run(store, config, *inputs, budget=...)``."""
    result: type[StepResult]
    output: str
    """The name later rows give this step's result among their inputs."""
    inputs: tuple[str, ...]
    """Names of ``run``'s inputs after ``store`` and ``config``: ``frame_ref``, ``object_index``,
    ``seed`` or an earlier row's ``output`` (a list of them, for a per-scene row after per-hypothesis ones)."""
    key: tuple[KeyPart, ...]
    """What of the inputs enters the step's digest, in order (besides backend, version, parameters)."""
    seed: str | None = None
    """The input the step's seed comes from: ``seed`` itself, or a result that carries one."""
    per: Literal["scene", "hypothesis"] = "scene"
    """``hypothesis``: once per object of the segmentation and seed; ``scene``: once per scene."""

    def bind(self, args: Sequence[Any], named: Mapping[str, Any]) -> dict[str, Any]:
        """The step's inputs by name, from a call's positional and keyword arguments (after store, config)."""
        if len(args) > len(self.inputs):
            raise TypeError(f"the {self.stage} step takes {len(self.inputs)} inputs ({', '.join(self.inputs)}), got {len(args)}")
        inputs = dict(zip(self.inputs, args, strict=False))
        inputs.update(named)
        missing = [name for name in self.inputs if name not in inputs]
        unknown = [name for name in inputs if name not in self.inputs]
        if missing or unknown:
            raise TypeError(f"the {self.stage} step's inputs: missing {missing}, unknown {unknown}")
        return inputs

    def identity(self, inputs: Mapping[str, Any]) -> tuple[list[str], int | None]:
        """The content hashes the computation depends on, and its seed."""
        hashes = [part for key in self.key for part in key.parts(inputs)]
        if self.seed is None:
            return hashes, None
        source = inputs[self.seed]
        return hashes, source.seed if isinstance(source, _Seeded) else int(source)


def segmentation_inputs(ref: FrameRef) -> list[str]:
    """What enumerate and segment depend on. They read the depth as read: the mixed pixels the
    ingest filter removes lie exactly on the boundaries between surfaces, and to a segmenter
    they are the depth jump that tells two touching objects apart; without them the two meet
    across a gap with no edge. The stages that lift masks to points read the filtered depth."""
    inputs = frame_inputs(ref)
    return inputs if ref.raw_depth is None else [*inputs, f"segmentation-depth:{ref.raw_depth.sha256}"]


def frame_inputs(ref: FrameRef) -> list[str]:
    inputs = [ref.rgb.sha256, ref.depth.sha256, ref.intrinsics.model_dump_json()]
    # The filter by name, version and parameters, not only through the depth it left: a frame
    # ingested without a filter keeps the keys it had before filters existed.
    return inputs if ref.ingest is None else [*inputs, f"ingest:{canonical_json(ref.ingest)}"]


def calls_per_scene(steps: Sequence[Step], hypotheses: int) -> dict[str, int]:
    """Step calls per stage that a scene with ``hypotheses`` (objects x seeds) needs.

    Rows after the fan-out run only when there is something to fan out over: an empty scene
    is committed right after the segmentation.
    """
    calls: dict[str, int] = {}
    fanned_out = False
    for step in steps:
        fanned_out = fanned_out or step.per == "hypothesis"
        count = hypotheses if step.per == "hypothesis" else (int(hypotheses > 0) if fanned_out else 1)
        calls[step.stage] = calls.get(step.stage, 0) + count
    return calls
