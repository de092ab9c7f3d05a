"""What a flow run is asked to do, as small pydantic models (deployment parameters).

A deployment names its pipeline the way a user does on the command line — a profile, a YAML
file, dotted overrides at any depth (``segment.duplicate_iou``, ``analysis.colour_merge``) — rather than as the resolved :class:`PipelineConfig`
(whose backend configs are plugins the server knows nothing about). Flows accept either.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.doctor import preflight


class PipelineChoice(BaseModel):
    """A pipeline by name: a profile, then a YAML file, then overrides (resolved on the worker)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    profile: str = Field(default="classical", description="Named set of backends: classical or foundation.")
    seeds: int | None = Field(default=None, ge=1, le=64, description="Hypotheses per object (default: the profile's).")
    config_file: str | None = Field(default=None, description="YAML file of per-stage backends, read on the worker.")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Dotted keys of the config tree ('segment.backend', 'analysis.colour_merge', 'seeds') to values, applied last.",
    )

    def build(self) -> PipelineConfig:
        """The resolved configuration (imports only the backends it names)."""
        return load_pipeline_config(
            self.profile, seeds=self.seeds, overrides=self.overrides, config_file=self.config_file
        )


def resolve_config(config: PipelineConfig | PipelineChoice | None) -> PipelineConfig:
    """A flow's ``config`` parameter as a :class:`PipelineConfig` (default: the classical profile),
    checked once before the flow's first scene: a missing package, weights folder or VLM server
    fails the run at once with the whole list (``PreflightFailed``), not every scene after its
    retries. The device is left to the workers, which may have the GPU this process lacks."""
    if config is None:
        config = load_pipeline_config()
    elif isinstance(config, PipelineChoice):
        config = config.build()
    preflight(config, aspects=("package", "weights", "endpoint"))
    return config
