"""The simulate stage's backend: the export parameters as a registered backend config."""

from __future__ import annotations

from scenecomplete.simulation.export import Exporter
from scenecomplete.simulation.params import ExportParams
from scenecomplete.stages.registry import BackendConfig


class MujocoExportConfig(BackendConfig, ExportParams):
    """MJCF + URDF export of the chosen scene (and its samples), settle-checked in MuJoCo (CPU)."""

    stage = "simulate"
    name = "mujoco"
    version = "1"

    def build(self) -> Exporter:
        return Exporter(self)
