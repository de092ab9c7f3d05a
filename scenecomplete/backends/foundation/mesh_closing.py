"""Closing a generated mesh: what every image-to-3D backend does to the model's raw output.

Generated meshes are usually closed but may carry floaters, small holes or non-manifold edges.
:func:`make_watertight` climbs a ladder, first success wins: clean; drop components below
``min_component_share`` of the surface area; ``as_is`` (one closed shell), ``union`` (several
closed shells: manifold3d boolean union), ``close_holes`` (PyMeshLab non-manifold repair and hole
closing), ``voxel_wrap`` (occupancy on a grid, interior filled, marching cubes; always closed).
Vertex colours are carried over (nearest source vertex); above ``max_faces`` the mesh is
decimated when that keeps it closed.
"""

from __future__ import annotations

import logging

import numpy as np
import trimesh
from trimesh.visual import ColorVisuals, TextureVisuals

from scenecomplete.errors import SceneCompleteError
from scenecomplete.geometry.repair import close_holes, is_closed, manifold_union, outward

log = logging.getLogger(__name__)


class GenerationError(SceneCompleteError, RuntimeError):
    """The model ran but produced no usable surface (empty or degenerate)."""



def _clean(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    colours = _vertex_colours(mesh)
    cleaned = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces),
        vertex_colors=colours,
        process=True,
        validate=True,
    )
    cleaned.update_faces(cleaned.unique_faces())
    cleaned.remove_unreferenced_vertices()
    return cleaned


def _vertex_colours(mesh: trimesh.Trimesh) -> np.ndarray | None:
    visual = mesh.visual
    # Face colours are ColorVisuals too, which give per-vertex colours themselves (no to_color).
    if isinstance(visual, ColorVisuals) and visual.kind in ("vertex", "face"):
        return np.asarray(visual.vertex_colors)
    if isinstance(visual, TextureVisuals) and visual.kind == "texture":
        return np.asarray(visual.to_color().vertex_colors)
    return None


def _carry_colours(target: trimesh.Trimesh, source: trimesh.Trimesh, colours: np.ndarray | None) -> trimesh.Trimesh:
    """Give ``target`` the colour of the nearest ``source`` vertex (a repair that rebuilt the
    surface loses them, and the scale stage matches the render's appearance)."""
    if colours is None or len(target.vertices) == 0:
        return target
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(np.asarray(source.vertices)).query(np.asarray(target.vertices))
    target.visual = trimesh.visual.ColorVisuals(target, vertex_colors=colours[nearest])
    return target


def _voxel_wrap(mesh: trimesh.Trimesh, resolution: int) -> trimesh.Trimesh:
    """Closed surface of ``mesh``'s filled occupancy on a grid of ``resolution`` cells along its
    longest side (open sheets become one cell thick)."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    pitch = float(np.max(mesh.extents)) / resolution
    grid = mesh.voxelized(pitch)
    occupied = np.pad(grid.matrix, 2)
    outside = ndimage.label(~occupied)[0]
    solid = occupied | (outside != outside[0, 0, 0])
    # A binary field puts ambiguous saddles exactly on the iso-level (non-manifold edges); a
    # slight blur breaks those ties.
    field = ndimage.gaussian_filter(solid.astype(np.float32), sigma=0.7)
    vertices, faces, _, _ = marching_cubes(field, level=0.5, allow_degenerate=False)
    vertices = (vertices - 2.0) @ grid.transform[:3, :3].T + grid.transform[:3, 3]
    wrapped = trimesh.Trimesh(vertices, faces[:, ::-1], process=True)
    trimesh.repair.fix_normals(wrapped)
    return outward(wrapped)


def _decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    import pymeshlab

    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices), face_matrix=np.asarray(mesh.faces)))
    meshset.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(max_faces), preservenormal=True, preservetopology=True, planarquadric=True
    )
    current = meshset.current_mesh()
    reduced = trimesh.Trimesh(current.vertex_matrix(), current.face_matrix(), process=True)
    return outward(reduced) if is_closed(outward(reduced)) else mesh


def make_watertight(
    mesh: trimesh.Trimesh,
    *,
    min_component_share: float = 0.02,
    resolution: int = 128,
    max_faces: int = 50000,
) -> tuple[trimesh.Trimesh, str]:
    """Close a generated mesh (the ladder of the module docstring, step 3).

    Args:
        mesh: the model's raw output, any scale.
        min_component_share: components with less than this share of the total surface area
            are floaters and are dropped (the largest is always kept).
        resolution: voxel-wrap grid cells along the longest side.
        max_faces: decimation target above which the result is simplified.

    Returns:
        ``(closed_mesh, method)``: ``closed_mesh.is_watertight`` holds, normals point outward,
        vertex colours are kept; ``method`` names the step that closed it.
    """
    if len(mesh.faces) == 0:
        raise GenerationError("the model returned an empty mesh")
    colours = _vertex_colours(mesh)
    source = mesh
    cleaned = _clean(mesh)
    components = cleaned.split(only_watertight=False)
    if not components:
        raise GenerationError("the model's mesh has no non-degenerate face")
    total = sum(c.area for c in components)
    largest = max(components, key=lambda c: c.area)
    kept = [c for c in components if c is largest or c.area >= min_component_share * total]

    def done(result: trimesh.Trimesh, method: str) -> tuple[trimesh.Trimesh, str]:
        if len(result.faces) > max_faces:
            result = _decimate(result, max_faces)
        if not result.is_watertight:  # pragma: no cover - every step above returns closed meshes
            raise GenerationError(f"{method} left the mesh open")
        return _carry_colours(result, source, colours), method

    if all(is_closed(outward(c)) for c in kept):
        if len(kept) == 1:
            return done(kept[0], "as_is")
        try:
            union = outward(manifold_union(kept))
            if is_closed(union):
                return done(union, "union")
        except ValueError as error:
            log.debug("manifold3d union failed (%s); trying the generic repairs", error)
    candidate = trimesh.util.concatenate(kept) if len(kept) > 1 else kept[0]
    assert isinstance(candidate, trimesh.Trimesh)  # meshes concatenate to a mesh (typed as any Geometry)
    try:
        closed = outward(close_holes(candidate))
        if is_closed(closed) and len(closed.split(only_watertight=False)) == 1:
            return done(closed, "close_holes")
    except Exception as error:  # noqa: BLE001 - PyMeshLab raises its own types; the wrap always works
        log.debug("PyMeshLab repair failed (%s); voxel-wrapping", error)
    return done(_voxel_wrap(candidate, resolution), "voxel_wrap")
