"""Collision shapes for an object: an approximate convex decomposition with a bounded part count.

The simulator collides convex shapes. CoACD (the default) cuts a mesh where it is concave and
returns the convex hulls of the pieces; V-HACD (``vhacdx``) is the older voxel method; a single
convex hull is exact for a convex object and a documented choice for speed. Each method is what
the configuration names: a missing package is an error that says what to install, never a quiet
switch to another method.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from scenecomplete.errors import BackendUnavailable

if TYPE_CHECKING:
    import trimesh

    from scenecomplete.simulation.params import ExportParams

_COACD_LOCK = threading.Lock()
"""CoACD is not thread-safe: two calls at once abort the process (its logger is created per call
under one global name), and a dataset runs scenes on threads. Calls take turns."""

MIN_PART_VOLUME_FRACTION = 1e-3
"""Parts smaller than this share of the object's hull volume are dropped: a sliver a simulator
cannot collide robustly, and no support for anything."""


def collision_parts(mesh: "trimesh.Trimesh", config: "ExportParams") -> list["trimesh.Trimesh"]:
    """Convex parts (each a closed convex mesh, object frame, metres) covering ``mesh``: at
    most ``config.max_hulls``, never none (the object's convex hull when a method returns nothing usable)."""
    hull = mesh.convex_hull
    if config.decomposition == "convex_hull":
        return [hull]
    reduced = decimated(mesh, config.decimate_faces, config.decimate_tolerance_m)
    if config.decomposition == "coacd":
        parts = _coacd(reduced, config)
    else:
        parts = _vhacd(reduced, config)
    floor = MIN_PART_VOLUME_FRACTION * max(float(hull.volume), 1e-12)
    kept = [part for part in parts if len(part.vertices) >= 4 and float(part.volume) > floor]
    kept.sort(key=lambda part: -float(part.volume))
    return kept[: config.max_hulls] or [hull]


def decimated(mesh: "trimesh.Trimesh", faces: int, tolerance_m: float = float("inf")) -> "trimesh.Trimesh":
    """``mesh`` reduced to about ``faces`` faces by quadric edge collapse (Open3D), as far as the
    result stays within ``tolerance_m`` of the mesh both ways; a mesh already that small is
    returned as it is.

    A reduction that strays further is redone with twice the faces, and the mesh itself is used
    when no reduction holds: quadric collapse of a mesh with many small handles (the repaired YCB
    can and plate have genus 90 and more) can fold it into a fraction of its volume.

    Not pymeshlab's edge collapse: in a process that has loaded the pipeline's other native
    libraries it corrupts the heap, and the process aborts when it exits.
    """
    import open3d as o3d
    import trimesh

    full = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    target = int(faces)
    while target < len(mesh.faces):
        out = full.simplify_quadric_decimation(target_number_of_triangles=target)
        reduced = trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.triangles), process=True)
        if len(reduced.faces) and surface_deviation(mesh, reduced) <= tolerance_m:
            return reduced
        target *= 2
    return mesh


def surface_deviation(first: "trimesh.Trimesh", second: "trimesh.Trimesh", samples: int = 2000) -> float:
    """The larger of the two one-sided distances (metres) from points of one surface to the other:
    its vertices, and up to ``samples`` points spread over its faces (seeded: the same meshes give
    the same number)."""
    import open3d as o3d
    import trimesh

    def farthest(points: np.ndarray, mesh: "trimesh.Trimesh") -> float:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
        )
        return float(scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))).numpy().max())

    def points_of(mesh: "trimesh.Trimesh") -> np.ndarray:
        spread, _ = trimesh.sample.sample_surface(mesh, samples, seed=0)
        return np.concatenate([np.asarray(mesh.vertices, np.float64), spread])

    return max(farthest(points_of(first), second), farthest(points_of(second), first))


def _coacd(mesh: "trimesh.Trimesh", config: "ExportParams") -> list["trimesh.Trimesh"]:
    try:
        import coacd
    except ImportError as error:
        raise BackendUnavailable(
            "the simulate stage's decomposition 'coacd' needs the coacd package: pip install 'scenecomplete[simulation]'"
            " (or set simulate.decomposition=convex_hull)"
        ) from error
    import trimesh

    with _COACD_LOCK:
        coacd.set_log_level("error")
        pieces = _run_coacd(coacd, mesh, config)
    return [trimesh.Trimesh(vertices, faces, process=True).convex_hull for vertices, faces in pieces]


def _run_coacd(coacd, mesh: "trimesh.Trimesh", config: "ExportParams") -> list:
    return coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32)),
        threshold=config.concavity,
        max_convex_hull=config.max_hulls,
        # CoACD cuts closed manifolds. Its remeshing pre-pass costs up to 15 CPU-s on a 5,000-face
        # mug, so it runs only for a mesh that is not already closed.
        preprocess_mode="off" if mesh.is_watertight else "on",
        resolution=300,
        mcts_iterations=10,
        mcts_max_depth=2,
        mcts_nodes=10,
        seed=0,
    )


def _vhacd(mesh: "trimesh.Trimesh", config: "ExportParams") -> list["trimesh.Trimesh"]:
    try:
        import vhacdx
    except ImportError as error:
        raise BackendUnavailable(
            "the simulate stage's decomposition 'vhacd' needs the vhacdx package: pip install vhacdx"
            " (or set simulate.decomposition=coacd)"
        ) from error
    import trimesh

    pieces = vhacdx.compute_vhacd(
        np.asarray(mesh.vertices, np.float64),
        np.asarray(mesh.faces, np.uint32),
        maxConvexHulls=config.max_hulls,
        resolution=100_000,
        asyncACD=False,
    )
    return [trimesh.Trimesh(vertices, faces, process=True).convex_hull for vertices, faces in pieces]
