"""Ray casting placed meshes into a pinhole camera (Open3D), for previews and checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.model import CameraIntrinsics

if TYPE_CHECKING:
    import trimesh


@dataclass(frozen=True, eq=False)
class InstanceRender:
    """Per pixel: ``instance`` (H, W) int, -1 for no hit; ``depth`` (H, W) float32 metres, 0 for
    no hit; ``normals`` (H, W, 3) camera-frame unit normals facing the camera."""

    instance: np.ndarray
    depth: np.ndarray
    normals: np.ndarray


def render_instances(meshes: Sequence["trimesh.Trimesh"], intrinsics: CameraIntrinsics) -> InstanceRender:
    """Render camera-frame meshes; the nearest surface wins each pixel."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ids = []
    for mesh in meshes:
        ids.append(
            scene.add_triangles(
                o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
            )
        )
    directions = pixel_rays(intrinsics).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(directions), directions], axis=1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t = hits["t_hit"].numpy()
    geometry = hits["geometry_ids"].numpy().astype(np.int64)
    normals = hits["primitive_normals"].numpy()
    hit = np.isfinite(t)
    lookup = np.full(max(ids, default=0) + 2, -1, dtype=np.int64)
    lookup[np.asarray(ids, dtype=np.int64)] = np.arange(len(ids))
    instance = np.where(hit, lookup[np.where(hit, geometry, -1)], -1)
    normals = np.where((np.sum(normals * directions, axis=1) > 0)[:, None], -normals, normals)
    shape = intrinsics.shape
    return InstanceRender(
        instance=instance.reshape(shape),
        depth=np.where(hit, t, 0.0).astype(np.float32).reshape(shape),  # z-unit rays: t is depth
        normals=np.where(hit[:, None], normals, 0.0).reshape(*shape, 3),
    )
