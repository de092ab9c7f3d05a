"""The bodies of a simulated scene: the world frame from the table, each object's mass and inertia.

The simulator's world is the table's: z up along the support plane's normal, the plane at
z = 0, origin under the objects' centre, x along the camera's x axis laid on the table. Every
exported file is in that frame; ``world_from_camera`` (in scene.json) takes camera-frame poses
there, so a planner can map the scene back onto the image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from scenecomplete.errors import InputError

if TYPE_CHECKING:
    import trimesh

    from scenecomplete.simulation.params import ExportParams


@dataclass(frozen=True, eq=False)
class SimObject:
    """One object to export: its mesh (object frame, metres), its object-to-camera pose ``(4, 4)``,
    its index in the scene and the prompt or category that names it (and chooses its density)."""

    index: int
    name: str
    mesh: "trimesh.Trimesh"
    pose: np.ndarray


@dataclass(frozen=True, eq=False)
class Body:
    """An object ready to write: collision parts, mass properties (object frame), world pose."""

    source: SimObject
    parts: list["trimesh.Trimesh"]
    mass: float
    density: float
    volume: float
    mass_from: str
    centre_of_mass: np.ndarray
    inertia: np.ndarray
    """``(3, 3)`` about the centre of mass, object axes, kg m^2."""
    world_pose: np.ndarray


@dataclass(frozen=True)
class Table:
    """The static table box: its top face is the plane z = 0 of the world, centred at ``centre``
    ``(2,)`` (x, y), ``half_size`` ``(3,)`` half extents, metres. ``source``: 'segmentation' or 'assumed'."""

    centre: np.ndarray
    half_size: np.ndarray
    source: str


def world_from_camera(table_plane: np.ndarray | None, objects: Sequence[SimObject]) -> tuple[np.ndarray, str]:
    """The ``(4, 4)`` camera-to-world transform, and where the table came from.

    ``table_plane`` is ``n . x + d = 0`` in the camera frame, ``n`` towards the camera (up). Without
    one the table is assumed under the objects, facing the camera's up (-y in OpenCV), at their
    lowest point, so the export still loads; the report says so.
    """
    if table_plane is not None:
        plane = np.asarray(table_plane, dtype=np.float64)
        norm = float(np.linalg.norm(plane[:3]))
        if plane.shape != (4,) or not np.isfinite(plane).all() or norm < 1e-9:
            raise InputError("segmentation.table_plane", f"a plane is 4 finite numbers with a non-zero normal, got {plane}")
        up, offset, source = plane[:3] / norm, plane[3] / norm, "segmentation"
    else:
        up = np.array([0.0, -1.0, 0.0])
        lowest = min((float(np.min(_placed(o) @ up)) for o in objects), default=0.0)
        offset, source = -lowest, "assumed"
    centres = np.array([_placed(o).mean(axis=0) for o in objects]) if objects else np.zeros((1, 3))
    centre = centres.mean(axis=0)
    origin = centre - (centre @ up + offset) * up
    x_axis = np.array([1.0, 0.0, 0.0]) - up[0] * up
    if np.linalg.norm(x_axis) < 1e-6:  # the camera looks along the table: take its z axis instead
        x_axis = np.array([0.0, 0.0, 1.0]) - up[2] * up
    x_axis /= np.linalg.norm(x_axis)
    camera_from_world = np.eye(4)
    camera_from_world[:3, :3] = np.column_stack([x_axis, np.cross(up, x_axis), up])
    camera_from_world[:3, 3] = origin
    world = np.eye(4)
    world[:3, :3] = camera_from_world[:3, :3].T
    world[:3, 3] = -camera_from_world[:3, :3].T @ origin
    return world, source


def _placed(obj: SimObject) -> np.ndarray:
    vertices = np.asarray(obj.mesh.vertices, dtype=np.float64)
    return vertices @ obj.pose[:3, :3].T + obj.pose[:3, 3]


def table_under(bodies: Sequence[Body], config: "ExportParams", source: str) -> Table:
    """A table box under every body's footprint, ``config.table_margin_m`` wider on each side."""
    if bodies:
        points = np.concatenate([_world_vertices(body) for body in bodies])
        low, high = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    else:
        low = high = np.zeros(2)
    half = (high - low) / 2 + config.table_margin_m
    half = np.maximum(half, 0.05)
    return Table(centre=(low + high) / 2, half_size=np.array([*half, config.table_thickness_m / 2]), source=source)


def _world_vertices(body: Body) -> np.ndarray:
    vertices = np.asarray(body.source.mesh.vertices, dtype=np.float64)
    return vertices @ body.world_pose[:3, :3].T + body.world_pose[:3, 3]


def mass_properties(mesh: "trimesh.Trimesh", density: float) -> tuple[float, float, str, np.ndarray, np.ndarray]:
    """Mass (kg), volume (m^3), what they came from, centre of mass ``(3,)`` and inertia ``(3, 3)``
    about it, for ``mesh`` filled at ``density`` kg/m^3.

    A closed, consistently wound mesh gives its own volume and inertia; any other (or one whose
    volume is degenerate) is taken as its convex hull, which is closed by construction.
    """
    source, solid = "mesh", mesh
    if not (mesh.is_watertight and mesh.is_winding_consistent and float(mesh.volume) > 1e-9):
        source, solid = "convex hull", mesh.convex_hull
    volume = float(solid.volume)
    if not np.isfinite(volume) or volume <= 1e-12:
        raise InputError("mesh", f"the object has no volume to give it a mass ({len(mesh.vertices)} vertices, hull {volume:.3g} m^3)")
    inertia = np.asarray(solid.moment_inertia, dtype=np.float64) * density
    return volume * density, volume, source, np.asarray(solid.center_mass, dtype=np.float64), inertia
