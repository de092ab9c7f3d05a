"""What a flow run is asked to do, as small pydantic models (deployment parameters).

A deployment names its pipeline the way a user does on the command line — a profile, a YAML
file, dotted overrides at any depth (``segment.duplicate_iou``, ``analysis.colour_merge``) — rather than as the resolved :class:`PipelineConfig`
(whose backend configs are plugins the server knows nothing about). Flows accept either.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config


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
    """A flow's ``config`` parameter as a :class:`PipelineConfig` (default: the classical profile)."""
    if config is None:
        return load_pipeline_config()
    if isinstance(config, PipelineChoice):
        return config.build()
    return config
