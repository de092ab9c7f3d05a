"""Simulation-ready export: MJCF and URDF of a reconstructed scene, and a settle check in MuJoCo.

- :mod:`.params`: how an export is made (decomposition, densities, friction, the check).
- :mod:`.backend`: the simulate stage's backend config (those parameters, registered).
- :mod:`.bodies`: the world frame from the table plane, mass and inertia from the mesh.
- :mod:`.decompose`: convex collision parts (CoACD, V-HACD or one hull), a bounded count.
- :mod:`.writers`: the MJCF scene, the URDFs, the OBJ meshes.
- :mod:`.settle`: MuJoCo loads the files, simulates, and measures what moved.
- :mod:`.export`: an object set to files and a settle report.

Nothing here imports MuJoCo or CoACD at import time: only the stage's backend needs them.
"""

from scenecomplete.simulation.backend import MujocoExportConfig
from scenecomplete.simulation.bodies import SimObject
from scenecomplete.simulation.export import SimulationExport, export_scene
from scenecomplete.simulation.report import ObjectSettle, SettleReport

__all__ = ["MujocoExportConfig", "ObjectSettle", "SettleReport", "SimObject", "SimulationExport", "export_scene"]
