"""Backend configs and the plugin registry.

A backend is chosen by a small pydantic config (nerfstudio style): the config names the backend,
holds its parameters, and ``build()`` returns the backend object. Configs are registered as
entry points in the ``scenecomplete.backends`` group under ``<stage>.<name>``, so a new model
is a plugin, not an edit to a switch statement.
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, ClassVar

from pydantic import BaseModel, ConfigDict, ValidationError

from scenecomplete.errors import ConfigError

if TYPE_CHECKING:
    from scenecomplete.stages.checks import Check

ENTRY_POINT_GROUP = "scenecomplete.backends"


class BackendConfig(BaseModel):
    """Base of every backend config. Subclasses set ``stage``, ``name`` and ``version``.

    Every field that changes the output is part of the artifact key, so two configs that differ
    in one parameter never share a cached result.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    stage: ClassVar[str]
    name: ClassVar[str]
    version: ClassVar[str]
    """Bump when the backend's output changes for the same inputs (code or weights)."""
    shared: ClassVar[tuple[str, ...]] = ()
    """Fields that are a section of the pipeline shared with other stages' backends (the
    classical tabletop ``analysis``): the pipeline sets them from its one top-level section of
    that name, so every stage that reads it reads the same value."""

    def build(self) -> Any:
        """Construct the backend object (load models here, once per process)."""
        raise NotImplementedError

    def uses_gpu(self) -> bool:
        """Whether this backend runs a model on a GPU (its tasks are then metered by the gpu limit)."""
        return False

    def checks(self) -> list[Check]:
        """What this backend needs on this machine and whether it is there (``scenecomplete doctor``,
        and the preflight of a run). Never raises for something missing: each check says what to do.
        Backends that need nothing beyond the project's own dependencies return none."""
        return []

    def key_version(self) -> str:
        """Version string that enters artifact keys; weights-backed configs add a digest."""
        return self.version

    def key_params(self) -> dict[str, Any]:
        """Parameters that enter artifact keys (all fields by default)."""
        return self.model_dump(mode="json")

    def describe(self) -> dict[str, Any]:
        """``{"backend": name, **fields}``: the form a profile or YAML file uses."""
        return {"backend": self.name, **self.model_dump(mode="json")}


def backend_names() -> dict[str, list[str]]:
    """Registered backend names per stage (nothing is imported). The stages themselves are the
    pipeline's (``pipeline.steps.stage_names()``); a plugin may register backends for any of them."""
    found: dict[str, list[str]] = {}
    for entry in entry_points(group=ENTRY_POINT_GROUP):
        stage, _, name = entry.name.partition(".")
        if name:
            found.setdefault(stage, []).append(name)
    return {stage: sorted(names) for stage, names in found.items()}


@cache
def backend_config_class(stage: str, name: str) -> type[BackendConfig]:
    """Import one backend's config class. Only the chosen backend is imported, so a plugin
    whose heavy dependencies are absent never breaks another backend."""
    for entry in entry_points(group=ENTRY_POINT_GROUP, name=f"{stage}.{name}"):
        return entry.load()
    known = ", ".join(backend_names().get(stage, [])) or "none installed"
    raise ConfigError(f"unknown {stage} backend {name!r} (known: {known})")


def load_backend_config(stage: str, spec: str | dict[str, Any] | BackendConfig) -> BackendConfig:
    """A config from a name (``"geometric"``), a mapping (``{"backend": "geometric", ...}``) or a config."""
    if isinstance(spec, BackendConfig):
        if spec.stage != stage:
            raise ConfigError(f"a {spec.stage} backend ({spec.name}) cannot run the {stage} stage")
        return spec
    if isinstance(spec, str):
        spec = {"backend": spec}
    fields = dict(spec)
    name = fields.pop("backend", None)
    if not isinstance(name, str):
        raise ConfigError(f"the {stage} stage needs a backend name (known: {', '.join(backend_names().get(stage, []))})")
    config_class = backend_config_class(stage, name)
    try:
        return config_class(**fields)
    except ValidationError as error:
        reasons = "; ".join(
            f"{'.'.join(map(str, (stage, *e['loc'])))}: {str(e['msg']).removeprefix('Value error, ')}" for e in error.errors()
        )
        raise ConfigError(f"invalid {stage} backend config for {name!r}: {reasons}") from error
