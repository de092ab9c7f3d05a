"""Pipeline configuration: one backend config per stage, named profiles, overrides."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_serializer, field_validator

from scenecomplete.datasets.limits import FrameLimits
from scenecomplete.errors import ConfigError
from scenecomplete.geometry.depth_filter import DepthFilterParams
from scenecomplete.stages.registry import STAGES, BackendConfig, load_backend_config

PROFILES: dict[str, dict[str, str | dict[str, Any]]] = {
    # CPU, no downloaded weights: runs anywhere, the default.
    "classical": {stage: "classical" for stage in STAGES},
    # The paper's models (GPU, local weights); missing packages or weights are a clear error.
    "foundation": {
        "enumerate": "vlm",
        "segment": "grounded_sam2",
        "inpaint": "diffusion",
        "generate": "instantmesh",
        "scale": "dinov2",
        "register": "foundationpose",
        "select": "classical",
    },
}

# Top-level settings a YAML file or an override names directly (no stage, no section).
LIMITS = ("frame_budget_s", "max_objects")


class IngestConfig(BaseModel):
    """How a frame is cleaned once as it enters the store, before any stage reads it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    filter_depth: bool = Field(default=True, description="Remove flying pixels and speckle from real-sensor depth.")
    depth_filter: DepthFilterParams = Field(
        default_factory=DepthFilterParams, description="Thresholds of the depth filter (geometry.depth_filter)."
    )
    # Limits only refuse a frame or let it through unchanged, so they are in no artifact key.
    limits: FrameLimits = Field(
        default_factory=FrameLimits, description="Caps and plausibility bounds a frame must meet (datasets.limits)."
    )


class PipelineConfig(BaseModel):
    """Which backend runs each stage, and how many hypotheses the generative stages sample."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    profile: str = Field(default="classical", description="Profile the stages came from, or 'custom'.")
    seeds: int = Field(default=4, ge=1, le=64, description="Hypotheses per object (seeds of inpaint and generate).")
    stages: dict[str, BackendConfig] = Field(description="Backend config per stage name.")
    ingest: IngestConfig = Field(default_factory=IngestConfig, description="Clean-up of the frame at ingest.")
    # The two limits below bound what a frame may cost; they never change a result, so they are
    # not part of any artifact key or of a manifest's stages (a rerun with other limits reuses all).
    frame_budget_s: float | None = Field(
        default=300.0, gt=0.0, description="Wall seconds a frame may take before it fails (null: unbounded)."
    )
    max_objects: int | None = Field(
        default=40, ge=1, description="More objects than this from segmentation fail the frame at once (null: any)."
    )

    @field_validator("stages", mode="before")
    @classmethod
    def _load(cls, value: Any) -> dict[str, BackendConfig]:
        if not isinstance(value, Mapping):
            raise ValueError("stages must map stage names to backend configs")
        missing = [stage for stage in STAGES if stage not in value]
        unknown = [stage for stage in value if stage not in STAGES]
        if missing or unknown:
            raise ValueError(f"stages missing: {missing}, unknown: {unknown}")
        return {stage: load_backend_config(stage, value[stage]) for stage in STAGES}

    @field_serializer("stages")
    def _describe(self, value: dict[str, BackendConfig]) -> dict[str, Any]:
        return {stage: config.describe() for stage, config in value.items()}

    def stage(self, name: str) -> BackendConfig:
        """The backend config of one stage."""
        return self.stages[name]


def load_pipeline_config(
    profile: str = "classical",
    *,
    seeds: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
) -> PipelineConfig:
    """A profile, then a YAML file, then ``stage.field=value`` overrides, each on top of the last.

    A YAML file maps stage names to a backend name or ``{backend: name, field: value, ...}``,
    and may set ``seeds``, ``ingest`` (``{filter_depth: false}``, ``{depth_filter: {noise_k: 4}}``)
    and the frame's limits (``frame_budget_s``, ``max_objects``). Overrides of the ingest section
    may go any depth: ``ingest.depth_filter.noise_k=4``; a limit is set by its name alone:
    ``frame_budget_s=600``.
    """
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r} (known: {', '.join(PROFILES)})")
    specs: dict[str, dict[str, Any]] = {
        stage: ({"backend": spec} if isinstance(spec, str) else dict(spec)) for stage, spec in PROFILES[profile].items()
    }
    custom = False
    chosen_seeds = 4
    ingest: dict[str, Any] = {}
    limits: dict[str, Any] = {}
    if config_file is not None:
        try:
            document = yaml.safe_load(Path(config_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as error:
            raise ConfigError(f"{config_file}: cannot read pipeline config ({error})") from error
        if not isinstance(document, dict):
            raise ConfigError(f"{config_file}: a pipeline config is a mapping of stage names")
        for key, value in document.items():
            if key == "seeds":
                chosen_seeds = int(value)
            elif key == "ingest":
                if not isinstance(value, Mapping):
                    raise ConfigError(f"{config_file}: 'ingest' must be a mapping of ingest settings")
                _merge(ingest, value)
            elif key in LIMITS:
                limits[key] = value
            elif key in STAGES:
                spec = {"backend": value} if isinstance(value, str) else dict(value)
                if spec.get("backend", specs[key]["backend"]) != specs[key]["backend"]:
                    specs[key] = spec
                else:
                    specs[key].update(spec)
                custom = True
            else:
                raise ConfigError(
                    f"{config_file}: unknown key {key!r} (stages: {', '.join(STAGES)}, seeds, ingest, {', '.join(LIMITS)})"
                )
    for dotted, value in (overrides or {}).items():
        if dotted in LIMITS:
            limits[dotted] = value
            continue
        stage, _, field = dotted.partition(".")
        if stage == "ingest" and field:
            _merge(ingest, _nest(field.split("."), value))
            continue
        if stage not in STAGES or not field:
            raise ConfigError(
                f"override {dotted!r} must look like <stage>.<field>, <stage>.backend, ingest.<field>[.<field>]"
                f" or one of {', '.join(LIMITS)}"
            )
        if field == "backend":
            specs[stage] = {"backend": value}
        else:
            specs[stage][field] = value
        custom = True
    if seeds is not None:
        chosen_seeds = seeds
    try:
        return PipelineConfig(
            profile="custom" if custom and _differs(specs, profile) else profile,
            seeds=chosen_seeds,
            stages=specs,
            ingest=ingest,
            **limits,
        )
    except ValidationError as error:
        reasons = "; ".join(_reason(e) for e in error.errors())
        raise ConfigError(f"invalid pipeline configuration: {reasons}") from error


def _differs(specs: dict[str, dict[str, Any]], profile: str) -> bool:
    base = PROFILES[profile]
    return any(spec.get("backend") != (base[s] if isinstance(base[s], str) else base[s]["backend"]) for s, spec in specs.items())


def _reason(error: Any) -> str:
    message = str(error["msg"]).removeprefix("Value error, ")
    # Stage errors name their field themselves; an ingest setting is named by its dotted path.
    location = error.get("loc") or ()
    named = location and (location[0] == "ingest" or location[0] in LIMITS)
    return f"{'.'.join(map(str, location))}: {message}" if named else message


def _nest(path: list[str], value: Any) -> dict[str, Any]:
    """``["a", "b"], v`` -> ``{"a": {"b": v}}``."""
    return {path[0]: _nest(path[1:], value)} if len(path) > 1 else {path[0]: value}


def _merge(into: dict[str, Any], update: Mapping[str, Any]) -> None:
    """Deep-merge ``update`` into ``into``: a nested section set twice keeps both settings."""
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = dict(value) if isinstance(value, Mapping) else value
