"""Exact RGB-D rendering of a table and objects by ray casting (Open3D ``RaycastingScene``).

One ray per pixel centre from the camera origin gives the exact depth (the hit's z in the camera
frame), the first surface hit (its instance), the surface normal and the hit point. Amodal masks
come from casting each object alone, only inside its projected bounding box. The colour image is
Lambertian shading under one directional light plus ambient light of a distinct base colour per
object, or of a per-point albedo (printed objects,
:class:`~scenecomplete.benchmark.appearance.PrintedTexture`); the table is grey with a
procedural wood-like texture, so image-space methods see a realistic, not perfectly uniform,
background, and an optional floor below it is tiled.

Conventions: OpenCV camera frame (x right, y down, z forward), metres, ``camera_to_world`` is the
4x4 transform of camera-frame points into the world frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import trimesh

from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.model import CameraIntrinsics

NO_SURFACE = -2
"""Instance id of pixels that see nothing."""
TABLE = -1
"""Instance id of pixels that see the table."""
FLOOR = -3
"""Instance id of pixels that see the floor (background, like :data:`NO_SURFACE`)."""

PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 35),
    "green": (40, 160, 60),
    "blue": (35, 75, 200),
    "yellow": (235, 205, 40),
    "orange": (240, 130, 25),
    "purple": (125, 50, 160),
    "cyan": (40, 190, 200),
    "magenta": (210, 50, 150),
    "brown": (120, 75, 40),
    "pink": (245, 150, 170),
    "white": (235, 235, 230),
    "black": (35, 35, 40),
}
"""Named base colours, chosen to be far apart in hue or lightness (and from the grey table)."""


def _o3d():
    import open3d as o3d

    return o3d


def _mesh_tensors(mesh: trimesh.Trimesh):
    o3d = _o3d()
    vertices = o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32))
    triangles = o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32))
    return vertices, triangles


def corner_normals(mesh: trimesh.Trimesh, crease_deg: float = 30.0) -> np.ndarray:
    """``(F, 3, 3)`` smooth-shading normal at each corner of each face, split at creases.

    A corner's normal is the area-weighted mean of the normals of the faces around its vertex
    that meet the corner's own face at less than ``crease_deg``: curved surfaces shade smoothly
    and box edges stay sharp.
    """
    faces = np.asarray(mesh.faces)
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    weighted = face_normals * np.asarray(mesh.area_faces, dtype=np.float64)[:, None]
    around = np.asarray(mesh.vertex_faces)  # (V, max valence), padded with -1
    neighbours = around[faces]  # (F, 3, K)
    valid = neighbours >= 0
    safe = np.where(valid, neighbours, 0)
    cosine = np.einsum("fckd,fd->fck", face_normals[safe], face_normals)
    keep = valid & (cosine >= np.cos(np.radians(crease_deg)))
    summed = np.einsum("fck,fckd->fcd", keep.astype(np.float64), weighted[safe])
    length = np.linalg.norm(summed, axis=-1, keepdims=True)
    flat = np.broadcast_to(face_normals[:, None, :], summed.shape)
    return np.where(length > 1e-15, summed / np.maximum(length, 1e-15), flat)


@dataclass(frozen=True, eq=False)
class RayHits:
    """What the rays through every pixel hit first.

    Attributes:
        depth: ``(H, W)`` float32 metres along the optical axis, 0 where nothing was hit.
        instance: ``(H, W)`` int16: object index, :data:`TABLE`, :data:`FLOOR` or :data:`NO_SURFACE`.
        normals: ``(H, W, 3)`` float32 unit normals in the camera frame, facing the camera,
            interpolated from vertex normals on objects; 0 where nothing was hit.
        points_world: ``(H, W, 3)`` float64 hit points in the world frame (NaN where no hit).
    """

    depth: np.ndarray
    instance: np.ndarray
    normals: np.ndarray
    points_world: np.ndarray


class SceneRaycaster:
    """Ray-casting scenes of a table and objects in the world frame, built once, viewed from anywhere.

    Args:
        object_meshes_world: each object's closed mesh placed in the world frame (metres).
        table_mesh_world: the table's mesh in the world frame, or None for no table.
        floor_mesh_world: the floor's mesh in the world frame, or None for no floor.
        corner_normals_world: each object's :func:`corner_normals` in the world frame, where
            the caller has them cached; computed here otherwise.
    """

    def __init__(
        self,
        object_meshes_world: Sequence[trimesh.Trimesh],
        table_mesh_world: trimesh.Trimesh | None = None,
        corner_normals_world: Sequence[np.ndarray] | None = None,
        floor_mesh_world: trimesh.Trimesh | None = None,
    ) -> None:
        o3d = _o3d()
        self._meshes = [m for m in object_meshes_world]
        self._scene = o3d.t.geometry.RaycastingScene()
        self._geometry_to_instance: dict[int, int] = {}
        for index, mesh in enumerate(self._meshes):
            geometry_id = self._scene.add_triangles(*_mesh_tensors(mesh))
            self._geometry_to_instance[int(geometry_id)] = index
        if table_mesh_world is not None:
            geometry_id = self._scene.add_triangles(*_mesh_tensors(table_mesh_world))
            self._geometry_to_instance[int(geometry_id)] = TABLE
        if floor_mesh_world is not None:
            geometry_id = self._scene.add_triangles(*_mesh_tensors(floor_mesh_world))
            self._geometry_to_instance[int(geometry_id)] = FLOOR
        self._table = table_mesh_world
        self._alone: list = [None] * len(self._meshes)
        if corner_normals_world is None:
            self._corner_normals = [corner_normals(m) for m in self._meshes]
        else:
            if len(corner_normals_world) != len(self._meshes):
                raise ValueError(f"{len(corner_normals_world)} corner normal arrays for {len(self._meshes)} objects")
            self._corner_normals = [np.asarray(c, dtype=np.float64) for c in corner_normals_world]

    @property
    def object_count(self) -> int:
        return len(self._meshes)

    def _rays(self, camera_to_world: np.ndarray, intrinsics: CameraIntrinsics, box=None) -> np.ndarray:
        directions = pixel_rays(intrinsics)
        if box is not None:
            v0, v1, u0, u1 = box
            directions = directions[v0:v1, u0:u1]
        rotation, origin = camera_to_world[:3, :3], camera_to_world[:3, 3]
        # Directions keep z = 1 in the camera frame, so the hit distance in units of the direction
        # length is the depth along the optical axis (a rotation keeps the length).
        world_directions = directions @ rotation.T
        origins = np.broadcast_to(origin, world_directions.shape)
        return np.concatenate([origins, world_directions], axis=-1).astype(np.float32)

    def cast(self, camera_to_world: np.ndarray, intrinsics: CameraIntrinsics) -> RayHits:
        """Depth, instance ids, normals and hit points for the whole image."""
        o3d = _o3d()
        camera_to_world = np.asarray(camera_to_world, dtype=np.float64)
        rays = self._rays(camera_to_world, intrinsics)
        result = self._scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = result["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit)
        geometry_ids = result["geometry_ids"].numpy()
        primitive_ids = result["primitive_ids"].numpy()
        uvs = result["primitive_uvs"].numpy().astype(np.float64)
        face_normals_world = result["primitive_normals"].numpy().astype(np.float64)

        instance = np.full(t_hit.shape, NO_SURFACE, dtype=np.int16)
        normals_world = face_normals_world.copy()
        for geometry_id, index in self._geometry_to_instance.items():
            where = hit & (geometry_ids == geometry_id)
            instance[where] = index
            if index >= 0 and where.any():
                corners = self._corner_normals[index][primitive_ids[where]]  # (K, 3, 3)
                u, v = uvs[where][:, 0:1], uvs[where][:, 1:2]
                # Open3D's barycentrics: p = (1 - u - v) a + u b + v c.
                normals_world[where] = (1.0 - u - v) * corners[:, 0] + u * corners[:, 1] + v * corners[:, 2]
        rotation = camera_to_world[:3, :3]
        normals = normals_world @ rotation  # world -> camera: R^T n, row-vector form
        length = np.linalg.norm(normals, axis=-1, keepdims=True)
        normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-12), 0.0)
        # Face the camera: a ray direction d and a visible surface's normal have d . n < 0.
        directions = pixel_rays(intrinsics)
        flip = np.sum(normals * directions, axis=-1) > 0
        normals[flip] *= -1.0
        normals[~hit] = 0.0

        depth = np.where(hit, t_hit, 0.0).astype(np.float32)
        points = rays[..., :3].astype(np.float64) + np.where(hit, t_hit, np.nan)[..., None] * rays[..., 3:].astype(
            np.float64
        )
        return RayHits(depth=depth, instance=instance, normals=normals.astype(np.float32), points_world=points)

    def _alone_scene(self, index: int):
        if self._alone[index] is None:
            o3d = _o3d()
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(*_mesh_tensors(self._meshes[index]))
            self._alone[index] = scene
        return self._alone[index]

    def amodal_masks(self, camera_to_world: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """``(N, H, W)`` bool: each object's full silhouette within the image, ignoring occluders."""
        o3d = _o3d()
        camera_to_world = np.asarray(camera_to_world, dtype=np.float64)
        world_to_camera = np.linalg.inv(camera_to_world)
        masks = np.zeros((len(self._meshes), intrinsics.height, intrinsics.width), dtype=bool)
        for index, mesh in enumerate(self._meshes):
            points = np.asarray(mesh.vertices) @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
            in_front = points[:, 2] > 1e-6
            if not in_front.any():
                continue
            pts = points[in_front]
            u = intrinsics.fx * pts[:, 0] / pts[:, 2] + intrinsics.cx
            v = intrinsics.fy * pts[:, 1] / pts[:, 2] + intrinsics.cy
            # Pixel centres whose ray can hit the object lie within the projected vertex box;
            # one pixel of margin covers the rounding. An object partly behind the camera
            # falls back to the whole image.
            if in_front.all():
                u0 = int(np.clip(np.floor(u.min()) - 1, 0, intrinsics.width))
                u1 = int(np.clip(np.ceil(u.max()) + 2, 0, intrinsics.width))
                v0 = int(np.clip(np.floor(v.min()) - 1, 0, intrinsics.height))
                v1 = int(np.clip(np.ceil(v.max()) + 2, 0, intrinsics.height))
            else:
                u0, u1, v0, v1 = 0, intrinsics.width, 0, intrinsics.height
            if u1 <= u0 or v1 <= v0:
                continue
            rays = self._rays(camera_to_world, intrinsics, box=(v0, v1, u0, u1))
            t_hit = self._alone_scene(index).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            masks[index, v0:v1, u0:u1] = np.isfinite(t_hit)
        return masks


def table_texture(points_world: np.ndarray, seed: int = 0, footprint_m: np.ndarray | float = 0.0) -> np.ndarray:
    """A grey, wood-grain-like albedo in ``[0, 1]`` for table points.

    Args:
        points_world: ``(..., 3)`` points on the table, metres (only x and y are used).
        seed: picks the grain's orientation and phase, so different scenes get different tables.
        footprint_m: ``(...)`` or scalar size of the pixel on the table; pattern frequencies the
            pixel cannot resolve are faded out (a Gaussian pre-filter), so distant, grazing
            table regions show a smooth grey instead of moire.

    Returns:
        ``(...,)`` float64 albedo around 0.55.
    """
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, np.pi)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    x, y = points_world[..., 0], points_world[..., 1]
    along = np.cos(angle) * x + np.sin(angle) * y
    across = -np.sin(angle) * x + np.cos(angle) * y
    sigma = 0.5 * np.asarray(footprint_m, dtype=np.float64)

    def fade(frequency_per_m: float) -> np.ndarray:
        return np.exp(-2.0 * (np.pi * sigma * frequency_per_m) ** 2)

    # Fine grain across the boards, slowly wavering, plus plank seams every 15 cm.
    grain = np.sin(2 * np.pi * (across * 90.0 + 0.8 * np.sin(2 * np.pi * along * 2.0 + phases[0])) + phases[1])
    blotch = np.sin(2 * np.pi * along * 3.3 + phases[2]) * np.sin(2 * np.pi * across * 2.1)
    seam = np.abs(((across / 0.15) % 1.0) - 0.5) > 0.485
    # A seam is a 4.5 mm dark line (3% of a plank).
    seam_resolved = fade(1.0 / 0.0045)
    albedo = 0.55 + 0.05 * grain * fade(90.0) + 0.04 * blotch - 0.15 * seam_resolved * seam
    # Where a seam cannot be resolved, its average darkening (0.15 over 3% of the width) stays.
    albedo = albedo - (1.0 - seam_resolved) * 0.15 * 0.03
    return np.clip(albedo, 0.0, 1.0)


def floor_texture(points_world: np.ndarray, seed: int = 0, footprint_m: np.ndarray | float = 0.0) -> np.ndarray:
    """A darker, tiled albedo in ``[0, 1]`` for floor points, so the floor beyond a table's edge
    reads as a different surface.

    Args:
        points_world: ``(..., 3)`` points on the floor, metres (only x and y are used).
        seed: picks the tiles' offset and their brightness.
        footprint_m: ``(...)`` or scalar pixel size on the floor; grout lines the pixel cannot
            resolve fade to their average darkening (as in :func:`table_texture`).

    Returns:
        ``(...,)`` float64 albedo around 0.33.
    """
    rng = np.random.default_rng(seed)
    offset = rng.uniform(0.0, 0.5, size=2)
    tile_m, grout_m = 0.5, 0.006
    x, y = points_world[..., 0] + offset[0], points_world[..., 1] + offset[1]
    ix, iy = np.floor(x / tile_m), np.floor(y / tile_m)
    # Per-tile brightness from the tile index through the usual shader sine hash (cheap, stateless).
    tile = np.mod(np.sin(ix * 12.9898 + iy * 78.233 + seed % 1000) * 43758.5453, 1.0)
    fx, fy = np.mod(x, tile_m) / tile_m, np.mod(y, tile_m) / tile_m
    half_grout = 0.5 * grout_m / tile_m
    grout = (np.minimum(fx, 1.0 - fx) < half_grout) | (np.minimum(fy, 1.0 - fy) < half_grout)
    resolved = np.exp(-2.0 * (np.pi * 0.5 * np.asarray(footprint_m, dtype=np.float64) / grout_m) ** 2)
    grout_fraction = 2.0 * grout_m / tile_m
    albedo = 0.30 + 0.06 * tile - 0.12 * (resolved * grout + (1.0 - resolved) * grout_fraction)
    return np.clip(albedo, 0.0, 1.0)


class SurfaceAlbedo(Protocol):
    """A per-point object colour (:class:`~scenecomplete.benchmark.appearance.PrintedTexture`)."""

    def albedo(self, points_world: np.ndarray) -> np.ndarray:
        """``(K, 3)`` float albedo, 0-255, at ``(K, 3)`` world points (metres)."""
        ...


def _footprint(hits: RayHits, intrinsics: CameraIntrinsics, where: np.ndarray) -> np.ndarray:
    """``(K,)`` pixel size on the surface at ``where``: range / focal length, stretched by the
    viewing angle."""
    rays = pixel_rays(intrinsics)[where]
    ray_length = np.linalg.norm(rays, axis=1)
    cosine = np.abs(np.sum(rays * hits.normals[where], axis=1)) / ray_length
    return hits.depth[where] * ray_length / intrinsics.fx / np.maximum(cosine, 0.05)


def shade(
    hits: RayHits,
    object_colours: Sequence[tuple[int, int, int]],
    intrinsics: CameraIntrinsics,
    light_direction_camera: tuple[float, float, float] | np.ndarray = (-0.3, -0.6, -1.0),
    ambient: float = 0.35,
    table_seed: int = 0,
    background_rgb: tuple[int, int, int] = (70, 70, 75),
    object_textures: Sequence[SurfaceAlbedo | None] | None = None,
) -> np.ndarray:
    """``(H, W, 3)`` uint8 Lambertian image of the hits.

    Args:
        hits: the ray-cast result.
        object_colours: base RGB (0-255) of each object index.
        intrinsics: the camera of ``hits`` (for the table texture's pixel footprint).
        light_direction_camera: direction *towards* the light in the camera frame (normalised
            here); the default light is above and slightly left of the camera.
        ambient: fraction of the base colour seen with no direct light.
        table_seed: see :func:`table_texture` (the floor's :func:`floor_texture` too).
        background_rgb: colour of pixels that see nothing.
        object_textures: per object index, a per-point albedo replacing its flat colour, or
            None (flat); None for all flat.
    """
    light = np.asarray(light_direction_camera, dtype=np.float64)
    light = light / np.linalg.norm(light)
    diffuse = np.clip(hits.normals.astype(np.float64) @ light, 0.0, 1.0)
    intensity = ambient + (1.0 - ambient) * diffuse
    image = np.empty((*hits.depth.shape, 3), dtype=np.float64)
    image[:] = np.asarray(background_rgb, dtype=np.float64)
    on_table = hits.instance == TABLE
    if on_table.any():
        footprint = _footprint(hits, intrinsics, on_table)
        albedo = table_texture(hits.points_world[on_table], seed=table_seed, footprint_m=footprint)
        image[on_table] = (albedo * intensity[on_table] * 255.0)[:, None] * np.array([1.0, 0.98, 0.95])
    on_floor = hits.instance == FLOOR
    if on_floor.any():
        albedo = floor_texture(hits.points_world[on_floor], seed=table_seed, footprint_m=_footprint(hits, intrinsics, on_floor))
        image[on_floor] = (albedo * intensity[on_floor] * 255.0)[:, None] * np.array([0.95, 0.97, 1.0])
    textures = list(object_textures) if object_textures is not None else [None] * len(object_colours)
    if len(textures) != len(object_colours):
        raise ValueError(f"{len(textures)} textures for {len(object_colours)} objects")
    for index, (colour, texture) in enumerate(zip(object_colours, textures, strict=True)):
        where = hits.instance == index
        if not where.any():
            continue
        if texture is None:
            image[where] = intensity[where][:, None] * np.asarray(colour, dtype=np.float64)[None, :]
        else:
            image[where] = intensity[where][:, None] * texture.albedo(hits.points_world[where])
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


@dataclass(frozen=True, eq=False)
class RenderedView:
    """A rendered frame with exact ground truth.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 exact depth in metres, 0 where nothing is hit.
        normals: ``(H, W, 3)`` float32 camera-frame unit normals facing the camera, 0 where no hit.
        instance: ``(H, W)`` int16 object index, :data:`TABLE`, :data:`FLOOR` or :data:`NO_SURFACE`.
        visible_masks: ``(N, H, W)`` bool, where each object is the first surface hit.
        amodal_masks: ``(N, H, W)`` bool, each object's silhouette ignoring occluders.
        visible_fractions: ``(N,)`` visible / amodal pixel counts (0 for an object out of view).
    """

    rgb: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    instance: np.ndarray
    visible_masks: np.ndarray
    amodal_masks: np.ndarray
    visible_fractions: np.ndarray


def visible_fractions(visible_masks: np.ndarray, amodal_masks: np.ndarray) -> np.ndarray:
    """``(N,)`` visible / amodal pixel counts, 0 where the amodal mask is empty."""
    visible = visible_masks.reshape(len(visible_masks), -1).sum(axis=1).astype(np.float64)
    amodal = amodal_masks.reshape(len(amodal_masks), -1).sum(axis=1).astype(np.float64)
    return np.divide(visible, amodal, out=np.zeros_like(visible), where=amodal > 0)


def render_scene(
    raycaster: SceneRaycaster,
    camera_to_world: np.ndarray,
    intrinsics: CameraIntrinsics,
    object_colours: Sequence[tuple[int, int, int]],
    light_direction_camera: tuple[float, float, float] | np.ndarray = (-0.3, -0.6, -1.0),
    ambient: float = 0.35,
    table_seed: int = 0,
    object_textures: Sequence[SurfaceAlbedo | None] | None = None,
) -> RenderedView:
    """Render the raycaster's scene from ``camera_to_world``: colour, exact depth, masks.

    Args:
        raycaster: the scene.
        camera_to_world: ``(4, 4)`` camera pose (OpenCV camera frame).
        intrinsics: the camera.
        object_colours: base RGB per object index.
        light_direction_camera, ambient, table_seed, object_textures: see :func:`shade`.
    """
    if len(object_colours) != raycaster.object_count:
        raise ValueError(f"{len(object_colours)} colours for {raycaster.object_count} objects")
    hits = raycaster.cast(camera_to_world, intrinsics)
    rgb = shade(hits, object_colours, intrinsics, light_direction_camera, ambient, table_seed, object_textures=object_textures)
    count = raycaster.object_count
    visible = hits.instance[None, :, :] == np.arange(count, dtype=np.int16)[:, None, None]
    amodal = raycaster.amodal_masks(camera_to_world, intrinsics)
    # A pixel seen on an object is on its silhouette; the or-guards against a ray grazing an
    # edge that one cast hits and the other misses.
    amodal |= visible
    return RenderedView(
        rgb=rgb,
        depth=hits.depth,
        normals=hits.normals,
        instance=hits.instance,
        visible_masks=visible,
        amodal_masks=amodal,
        visible_fractions=visible_fractions(visible, amodal),
    )
