"""The simulate stage's backend: the export parameters as a registered backend config."""

from __future__ import annotations

import importlib
import importlib.metadata
from functools import partial

from pydantic import Field

from scenecomplete.errors import BackendUnavailable
from scenecomplete.simulation.export import Exporter
from scenecomplete.simulation.params import ExportParams
from scenecomplete.stages.checks import Check, probe
from scenecomplete.stages.registry import BackendConfig

INSTALL = "pip install 'scenecomplete[simulation]' -c constraints.txt (scripts/setup.sh installs it)"


class MujocoExportConfig(BackendConfig, ExportParams):
    """MJCF + URDF export of the chosen scene (and, on request, its samples), settle-checked in MuJoCo (CPU)."""

    stage = "simulate"
    name = "mujoco"
    version = "3"

    export_samples: bool = Field(
        default=False,
        description="Also export and settle each further sample (select.samples > 1); each costs a full export.",
    )

    def build(self) -> Exporter:
        return Exporter(self)

    def checks(self) -> list[Check]:
        """MuJoCo, and the package of the chosen decomposition (none for one convex hull)."""
        needed = ["mujoco", {"coacd": "coacd", "vhacd": "vhacdx"}.get(self.decomposition)]
        return [probe("package", module, partial(_version, module)) for module in needed if module]


def _version(module: str) -> str:
    try:
        importlib.import_module(module)
    except ImportError as error:
        raise BackendUnavailable(f"the simulate stage needs the {module!r} package ({error}); {INSTALL}") from error
    try:
        return importlib.metadata.version(module)
    except importlib.metadata.PackageNotFoundError:
        return "version unknown"
