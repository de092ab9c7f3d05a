"""Pipeline configuration: one tree, named profiles, overrides at any depth.

The tree a profile, a YAML file and ``--set`` overrides all write is the same::

    seeds: 4
    frame_budget_s: 300
    max_objects: 40
    ingest:   {filter_depth: true, depth_filter: {noise_k: 3.0}, limits: {max_pixels: ...}}
    analysis: {colour_merge: 10.0, ...}    # shared: one section, read by every stage that uses it
    enumerate: {backend: classical}
    segment:   {backend: classical, duplicate_iou: 0.5}
    ...

A **profile** is such a tree (nerfstudio's presets): it names each stage's backend and may set
anything else. A YAML file is merged on top of it, then each override ``a.b.c=value`` on top of
that. Every key is checked against the schema at its level, so a misspelt key is one line naming
it and listing what is valid there.

A **shared section** is a part of the tree that several stages' backends read: a backend config
lists the fields it takes from the pipeline in ``BackendConfig.shared``. The classical enumerator
and segmenter both read ``analysis`` (the tabletop analysis), so it is one top-level section and
both stages get the same value, and both stages' cache keys follow it. ``segment.analysis.x`` and
``enumerate.analysis.x`` are other spellings of ``analysis.x``.
"""

from __future__ import annotations

import copy
import difflib
import typing
from pathlib import Path
from typing import Annotated, Any, Mapping

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_serializer,
    field_validator,
    model_validator,
)

from scenecomplete.datasets.limits import FrameLimits
from scenecomplete.errors import ConfigError
from scenecomplete.geometry.depth_filter import DepthFilterParams
from scenecomplete.pipeline.steps import stage_names
from scenecomplete.stages.registry import BackendConfig, backend_config_class, load_backend_config

PROFILES: dict[str, dict[str, Any]] = {
    # CPU, no downloaded weights: runs anywhere, the default.
    "classical": {
        **{stage: {"backend": "classical"} for stage in stage_names() if stage != "simulate"},
        "simulate": {"backend": "mujoco"},
    },
    # The paper's models (GPU, local weights); missing packages or weights are a clear error.
    "foundation": {
        "enumerate": {"backend": "vlm"},
        "segment": {"backend": "grounded_sam2"},
        "inpaint": {"backend": "diffusion"},
        "generate": {"backend": "instantmesh"},
        "scale": {"backend": "dinov2"},
        "register": {"backend": "foundationpose"},
        "select": {"backend": "classical"},
        "simulate": {"backend": "mujoco"},
    },
}
# The paper's other models with no VLM (a GPU machine without an external API): the classical
# enumerator names the objects the tabletop analysis finds ("red box"), and Grounding DINO takes
# those names as its prompts. Chosen by name, never as a fallback when the VLM is unreachable.
PROFILES["foundation-offline"] = {**PROFILES["foundation"], "enumerate": {"backend": "classical"}}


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
        missing = [stage for stage in stage_names() if stage not in value]
        unknown = [stage for stage in value if stage not in stage_names()]
        if missing or unknown:
            raise ValueError(f"stages missing: {missing}, unknown: {unknown}")
        return {stage: load_backend_config(stage, value[stage]) for stage in stage_names()}

    @model_validator(mode="after")
    def _shared_sections_agree(self) -> "PipelineConfig":
        # Two stages reading one shared section with two values would split what the profile
        # presents as one analysis (and give the two stages keys that disagree about it).
        first: dict[str, tuple[str, Any]] = {}
        for stage, config in self.stages.items():
            for section in config.shared:
                value = getattr(config, section)
                owner, seen = first.setdefault(section, (stage, value))
                if seen != value:
                    raise ValueError(
                        f"{owner}.{section} and {stage}.{section} differ, but {section!r} is one section shared by"
                        f" both stages: set it once, as {section}.<field>"
                    )
        return self

    @field_serializer("stages")
    def _describe(self, value: dict[str, BackendConfig]) -> dict[str, Any]:
        return {stage: config.describe() for stage, config in value.items()}

    def stage(self, name: str) -> BackendConfig:
        """The backend config of one stage."""
        return self.stages[name]


SETTINGS = tuple(name for name in PipelineConfig.model_fields if name not in ("profile", "stages"))
"""Top-level keys of the tree besides the stages and the shared sections."""


def load_pipeline_config(
    profile: str = "classical",
    *,
    seeds: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
) -> PipelineConfig:
    """A profile, then a YAML file, then dotted overrides, each merged on top of the last.

    A YAML file is a part of the tree (see the module docstring): a stage maps to a backend name
    or ``{backend: name, field: value, ...}``; a stage given another backend than the one below it
    starts from that backend's defaults. Overrides name a key at any depth:
    ``segment.duplicate_iou=0.4``, ``analysis.colour_merge=12``, ``ingest.depth_filter.noise_k=4``,
    ``generate.backend=instantmesh``, ``frame_budget_s=600``.
    """
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r} (known: {', '.join(PROFILES)})")
    tree: dict[str, Any] = {}
    _apply(tree, PROFILES[profile], f"profile {profile!r}")
    if config_file is not None:
        try:
            document = yaml.safe_load(Path(config_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as error:
            raise ConfigError(f"{config_file}: cannot read pipeline config ({error})") from error
        if not isinstance(document, dict):
            raise ConfigError(f"{config_file}: a pipeline config is a mapping of sections (stages, seeds, ingest, ...)")
        _apply(tree, document, str(config_file))
    for dotted, value in (overrides or {}).items():
        path = str(dotted).split(".")
        if not all(path):
            raise ConfigError(f"override {dotted!r}: a key is dotted names, like segment.duplicate_iou or seeds")
        _apply(tree, _nest(path, value), f"override {dotted!r}")
    if seeds is not None:
        tree["seeds"] = seeds
    return _build(tree, profile)


# ------------------------------------------------------------------------------- merging layers


def _apply(tree: dict[str, Any], update: Mapping[str, Any], source: str) -> None:
    """Merge one layer (a profile, a YAML document, one override) into ``tree``, checking its keys."""
    update = {key: _stage_section(key, value, source) if key in stage_names() else value for key, value in update.items()}
    for key, value in update.items():
        if key in stage_names() and value.get("backend", tree.get(key, {}).get("backend")) != tree.get(key, {}).get("backend"):
            tree[key] = copy.deepcopy(value)  # another backend: its own defaults, not the last one's fields
        elif isinstance(value, Mapping) and isinstance(tree.get(key), dict):
            _merge(tree[key], value)
        else:
            tree[key] = copy.deepcopy(dict(value)) if isinstance(value, Mapping) else value
    classes = _backend_classes(tree)
    _check_keys(update, classes, source)
    _hoist_shared(tree, update, classes, source)


def _stage_section(stage: str, value: Any, source: str) -> dict[str, Any]:
    if isinstance(value, str):
        return {"backend": value}
    if isinstance(value, Mapping):
        return dict(value)
    raise ConfigError(
        f"{source}: {stage} must be a backend name or a mapping of its settings"
        f" (as overrides: {stage}.backend=<name>, {stage}.<field>=<value>)"
    )


def _backend_classes(tree: Mapping[str, Any]) -> dict[str, type[BackendConfig]]:
    classes = {}
    for stage in stage_names():
        if stage in tree:
            name = tree[stage].get("backend")
            if not isinstance(name, str):
                raise ConfigError(f"the {stage} stage needs a backend name ({stage}.backend)")
            classes[stage] = backend_config_class(stage, name)
    return classes


def _shared_models(classes: Mapping[str, type[BackendConfig]]) -> dict[str, type[BaseModel]]:
    """Each shared section the chosen backends read, with its schema."""
    found: dict[str, type[BaseModel]] = {}
    for config_class in classes.values():
        for section in config_class.shared:
            model = _model_of(config_class.model_fields[section].annotation)
            if model is None:
                raise TypeError(f"{config_class.__name__}.{section} is shared, so it must be a pydantic model")
            found.setdefault(section, model)
    return found


def _hoist_shared(tree: dict[str, Any], update: Mapping[str, Any], classes: Mapping[str, type[BackendConfig]], source: str) -> None:
    """Move ``<stage>.<shared>`` settings into the top-level shared section they spell."""
    for section in _shared_models(classes):
        spellings = [(section, update[section])] if isinstance(update.get(section), Mapping) else []
        for stage, config_class in classes.items():
            if section in config_class.shared and section in tree[stage]:
                value = tree[stage].pop(section)
                if isinstance(value, Mapping):
                    spellings.append((f"{stage}.{section}", value))
                    _merge(tree.setdefault(section, {}), value)
        leaves: dict[str, tuple[str, Any]] = {}
        for spelled, value in spellings:
            for leaf, item in _leaves(value):
                where, seen = leaves.setdefault(leaf, (spelled, item))
                if seen != item:
                    raise ConfigError(
                        f"{source}: {where}.{leaf}={seen!r} and {spelled}.{leaf}={item!r} set one shared section"
                        f" twice; set {section}.{leaf} once"
                    )


def _check_keys(update: Mapping[str, Any], classes: Mapping[str, type[BackendConfig]], source: str) -> None:
    shared = _shared_models(classes)
    valid = [*SETTINGS, *shared, *stage_names()]
    for key, value in update.items():
        if key in stage_names():
            config_class = classes[key]
            extra = {section: shared[section] for section in config_class.shared}
            _check_model(value, config_class, key, source, allowed=("backend",), models=extra)
        elif key in shared:
            _check_model(value, shared[key], key, source)
        elif key in SETTINGS:
            field = PipelineConfig.model_fields[key]
            model = _model_of(field.annotation)
            if model is not None:
                _check_model(value, model, key, source)
                continue
            # Checked in its own layer, since a later one may replace it (the CLI always passes seeds).
            try:
                annotated: Any = Annotated[field.annotation, field]  # a type built at run time
                TypeAdapter(annotated).validate_python(value)
            except ValidationError as error:
                raise ConfigError(f"invalid pipeline configuration in {source}: {_reasons(error, key)} (got {value!r})") from error
        else:
            raise ConfigError(_unknown(source, key, "", valid))


def _check_model(
    value: Any,
    model: type[BaseModel],
    path: str,
    source: str,
    allowed: tuple[str, ...] = (),
    models: Mapping[str, type[BaseModel]] | None = None,
) -> None:
    if not isinstance(value, Mapping):
        return  # not a section: the model's own validation names the wrong type
    fields = model.model_fields
    for key, item in value.items():
        if key in allowed:
            continue
        if key not in fields:
            raise ConfigError(_unknown(source, key, path, [*allowed, *fields]))
        nested = (models or {}).get(key) or _model_of(fields[key].annotation)
        if nested is not None:
            _check_model(item, nested, f"{path}.{key}", source)


def _unknown(source: str, key: str, path: str, valid: list[str]) -> str:
    near = difflib.get_close_matches(str(key), valid, n=1)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    where = f" under {path}" if path else ""
    return f"{source}: unknown key {key!r}{where}{hint} (valid{where}: {', '.join(valid)})"


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model a field holds (``Model`` or ``Model | None``), else None."""
    for candidate in (annotation, *typing.get_args(annotation)):
        if isinstance(candidate, type) and issubclass(candidate, BaseModel):
            return candidate
    return None


# ------------------------------------------------------------------------------- building


def _build(tree: Mapping[str, Any], profile: str) -> PipelineConfig:
    classes = _backend_classes(tree)
    shared = _shared_models(classes)
    for section in tree:
        if section not in stage_names() and section not in SETTINGS and section not in shared:
            readers = ", ".join(f"{stage}: {tree[stage]['backend']}" for stage in stage_names())
            raise ConfigError(f"{section!r} is set, but no backend of this pipeline reads it ({readers})")
    sections = {}
    for section, model in shared.items():
        try:
            sections[section] = model(**tree.get(section, {}))
        except ValidationError as error:
            raise ConfigError(f"invalid pipeline configuration: {_reasons(error, section)}") from error
    stages = {
        stage: {**tree[stage], **{section: sections[section] for section in classes[stage].shared}} for stage in stage_names()
    }
    try:
        return PipelineConfig.model_validate(
            {
                "profile": "custom" if _differs(tree, profile) else profile,
                "stages": stages,
                **{key: tree[key] for key in SETTINGS if key in tree},
            }
        )
    except ValidationError as error:
        raise ConfigError(f"invalid pipeline configuration: {_reasons(error)}") from error


def _differs(tree: Mapping[str, Any], profile: str) -> bool:
    """Whether any stage runs another backend than the profile names (other parameters do not count)."""
    base = PROFILES[profile]
    return any(tree[stage]["backend"] != base[stage]["backend"] for stage in stage_names())


def _reasons(error: ValidationError, section: str = "") -> str:
    return "; ".join(_reason(e, section) for e in error.errors())


def _reason(error: Any, section: str = "") -> str:
    message = str(error["msg"]).removeprefix("Value error, ")
    # Stage errors name their field themselves; any other setting is named by its dotted path.
    location = tuple(map(str, error.get("loc") or ()))
    if section:
        location = (section, *location)
    named = location and location[0] != "stages"
    return f"{'.'.join(location)}: {message}" if named else message


def _leaves(value: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``{"a": {"b": 1}}`` -> ``[("a.b", 1)]``."""
    found = []
    for key, item in value.items():
        dotted = f"{prefix}{key}"
        found += _leaves(item, f"{dotted}.") if isinstance(item, Mapping) else [(dotted, item)]
    return found


def _nest(path: list[str], value: Any) -> dict[str, Any]:
    """``["a", "b"], v`` -> ``{"a": {"b": v}}``."""
    return {path[0]: _nest(path[1:], value)} if len(path) > 1 else {path[0]: value}


def _merge(into: dict[str, Any], update: Mapping[str, Any]) -> None:
    """Deep-merge ``update`` into ``into``: a nested section set twice keeps both settings."""
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = copy.deepcopy(dict(value)) if isinstance(value, Mapping) else value
