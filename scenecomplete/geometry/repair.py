"""Closing triangle meshes: the repair steps shared by the YCB ground truth and the generators."""

from __future__ import annotations

import numpy as np
import trimesh


def is_closed(mesh: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound and enclosing a positive volume."""
    return bool(len(mesh.faces)) and mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Flip a closed shell wound inside-out (negative signed volume), in place; returns it."""
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


def manifold_union(shells: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Boolean union of closed shells with manifold3d (robust where they overlap)."""
    import manifold3d

    result = None
    for shell in shells:
        solid = manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(shell.vertices, dtype=np.float32),
                tri_verts=np.asarray(shell.faces, dtype=np.uint32),
            )
        )
        if solid.status() != manifold3d.Error.NoError:
            raise ValueError(f"manifold3d rejected a shell: {solid.status()}")
        result = solid if result is None else result + solid
    if result is None:
        raise ValueError("union of no shells")
    out = result.to_mesh()
    return trimesh.Trimesh(vertices=np.asarray(out.vert_properties)[:, :3], faces=np.asarray(out.tri_verts), process=True)


def close_holes(mesh: trimesh.Trimesh, max_hole_edges: int = 100_000) -> trimesh.Trimesh:
    """PyMeshLab: merge duplicate vertices, repair non-manifold edges and vertices, close holes."""
    import pymeshlab

    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices), face_matrix=np.asarray(mesh.faces)))
    meshset.meshing_remove_duplicate_vertices()
    meshset.meshing_repair_non_manifold_edges()
    meshset.meshing_repair_non_manifold_vertices()
    meshset.meshing_close_holes(maxholesize=max_hole_edges)
    current = meshset.current_mesh()
    closed = trimesh.Trimesh(vertices=current.vertex_matrix(), faces=current.face_matrix(), process=True)
    trimesh.repair.fix_normals(closed)
    return closed
