"""Deployment parameters as pydantic models: what a run of each deployment is asked to do.

A deployment's defaults are one of these, dumped to JSON; a user overrides any field when
starting a run (UI, ``prefect deployment run ... --param``, ``run_deployment``). The Prefect
server validates runs against the flow's parameter schema, which these models mirror.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from flows.params import PipelineChoice


class _Parameters(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def parameters(self) -> dict[str, Any]:
        """The flow parameters (JSON; unset optional fields left to the flow's defaults)."""
        return self.model_dump(mode="json", exclude_none=True)


class SceneRun(_Parameters):
    """Reconstruct one scene, every stage its own task (``flows.scene.reconstruct_scene_flow``)."""

    dataset_url: str = Field(description="Dataset root: local path or fsspec URL.")
    out_url: str = Field(description="Artifact store URL for the results.")
    scene_id: str | None = Field(default=None, description="The scene; required when a run starts.")
    layout: str | None = Field(default=None, description="Reader name; None: detected.")
    config: PipelineChoice = Field(default_factory=PipelineChoice, description="Pipeline: profile, seeds, overrides.")
    storage_block: str | None = Field(default=None, description="S3Storage block with the store's credentials.")


class DatasetRun(_Parameters):
    """Reconstruct a dataset (``flows.dataset.reconstruct_dataset``)."""

    dataset_url: str = Field(description="Dataset root: local path or fsspec URL (upstream, GraspNet-1B, BOP).")
    out_url: str = Field(description="Artifact store URL for the results (file://, s3://).")
    layout: str | None = Field(default=None, description="Reader name; None: detected.")
    config: PipelineChoice = Field(default_factory=PipelineChoice, description="Pipeline: profile, seeds, overrides.")
    max_in_flight: int = Field(default=8, ge=1, description="Scenes submitted but not finished, at most.")
    storage_block: str | None = Field(default=None, description="S3Storage block: the S3 server of the dataset and the results.")
    shard: str | None = Field(default=None, description="'i/N': only part i of N of the scenes (N runs split a dataset).")


class ReprocessRun(DatasetRun):
    """Bring a dataset up to date with the installed backends (``flows.reprocess.reprocess``)."""


class EvaluationRun(DatasetRun):
    """Reconstruct and score a dataset with ground truth (``flows.evaluate.evaluate_dataset``)."""

    reconstruct: bool = Field(default=True, description="False: score only what is committed.")
    baselines: list[str] = Field(default_factory=lambda: ["partial", "hull_extrude"], description="Baselines scored beside.")
