"""Ray-cast rendering of triangle meshes into a pinhole camera (Open3D ``RaycastingScene``, CPU).

Every image has the camera's ``(H, W)`` size and uses the OpenCV frame (x right, y down,
z forward, metres). Depth is the z coordinate of the first hit, like a depth sensor's, not the
distance along the ray. Only the pixels inside the projected bounding box of the meshes are
cast, so rendering a small object in a large image costs what its footprint costs.

:func:`render_mesh` and :func:`render_meshes` are the pure entry points. :class:`MeshRaycaster`
keeps one mesh's bounding volume hierarchy in the mesh's own frame, for callers that render or
query the same mesh under many poses (registration, selection).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from scenecomplete.model import CameraIntrinsics

if TYPE_CHECKING:
    import trimesh

_INVALID = np.uint32(o3d.t.geometry.RaycastingScene.INVALID_ID)
_GREY = np.array([200, 200, 200], dtype=np.float64)
# Vertices closer to the camera plane than this make the projected bounding box meaningless
# (they project towards infinity); such meshes are cast over the whole image.
_NEAR_PLANE = 1e-6


@dataclass(frozen=True, eq=False)
class RenderResult:
    """What a camera sees of one or several meshes.

    Attributes:
        depth: ``(H, W)`` float32 z-depth of the first hit, metres; 0 where no mesh is hit.
        normals: ``(H, W, 3)`` float32 unit surface normals in the camera frame, turned to face
            the camera (a closed mesh seen from outside needs no turning); 0 where empty.
        mask: ``(H, W)`` bool, pixels that hit a mesh.
        triangle_ids: ``(H, W)`` int64 index of the hit triangle in its mesh; -1 where empty.
        instance: ``(H, W)`` int32 index of the hit mesh in the input order; -1 where empty.
        shading: ``(H, W)`` float32 head-light Lambert term ``|cos|`` between normal and ray,
            in ``[0, 1]``; 0 where empty.
        rgb: ``(H, W, 3)`` uint8 colour (the mesh's vertex/face colours, grey where it has none)
            times ``ambient + (1 - ambient) * shading``; the background colour where empty.
        has_colour: per input mesh, whether it carried colours (False: the grey default).
    """

    depth: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    triangle_ids: np.ndarray
    instance: np.ndarray
    shading: np.ndarray
    rgb: np.ndarray
    has_colour: tuple[bool, ...]


def render_mesh(
    mesh: trimesh.Trimesh,
    intrinsics: CameraIntrinsics,
    camera_from_mesh: np.ndarray,
    *,
    ambient: float = 0.3,
    background: Sequence[int] = (255, 255, 255),
) -> RenderResult:
    """Render one mesh seen by ``intrinsics`` placed by a 4x4 ``camera_from_mesh`` transform.

    Args:
        mesh: triangle mesh in its own frame (metres, or any unit: depth comes out in it).
        intrinsics: the camera; fixes the image size.
        camera_from_mesh: ``(4, 4)`` rigid transform taking mesh coordinates to the camera frame.
        ambient: share of the colour kept on surfaces seen edge-on, in ``[0, 1]``.
        background: RGB of pixels that hit nothing.
    """
    return render_meshes([mesh], intrinsics, [camera_from_mesh], ambient=ambient, background=background)


def render_meshes(
    meshes: Sequence[trimesh.Trimesh],
    intrinsics: CameraIntrinsics,
    camera_from_meshes: Sequence[np.ndarray] | None = None,
    *,
    ambient: float = 0.3,
    background: Sequence[int] = (255, 255, 255),
) -> RenderResult:
    """Render several meshes together; ``RenderResult.instance`` says which one each pixel sees.

    Args:
        meshes: K triangle meshes, each in its own frame.
        intrinsics: the camera.
        camera_from_meshes: K ``(4, 4)`` transforms, one per mesh; None when the meshes are
            already in the camera frame.
        ambient: share of the colour kept on surfaces seen edge-on.
        background: RGB of pixels that hit nothing.
    """
    if camera_from_meshes is None:
        camera_from_meshes = [np.eye(4)] * len(meshes)
    if len(camera_from_meshes) != len(meshes):
        raise ValueError(f"{len(meshes)} meshes but {len(camera_from_meshes)} transforms")
    scene = o3d.t.geometry.RaycastingScene()
    placed = []
    for mesh, transform in zip(meshes, camera_from_meshes, strict=True):
        transform = _check_transform(transform)
        vertices = np.asarray(mesh.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
        _add_triangles(scene, vertices, mesh.faces)
        placed.append(vertices)
    region = _footprint(placed, intrinsics)
    hits = _cast(scene, intrinsics, region, np.eye(4))
    return _assemble(hits, meshes, intrinsics, region, np.eye(3), ambient, background)


class MeshRaycaster:
    """One mesh's ray-casting structure, built once in the mesh frame and queried under any pose.

    Building the hierarchy costs about as much as casting a few hundred thousand rays, so a
    caller that renders the same mesh under many poses (registration starts, selection) keeps
    one of these instead of calling :func:`render_mesh` each time.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self._scene = o3d.t.geometry.RaycastingScene()
        _add_triangles(self._scene, self.vertices, mesh.faces)

    def render(
        self,
        intrinsics: CameraIntrinsics,
        camera_from_mesh: np.ndarray,
        *,
        ambient: float = 0.3,
        background: Sequence[int] = (255, 255, 255),
    ) -> RenderResult:
        """Same result as :func:`render_mesh` for this mesh, without rebuilding the hierarchy."""
        transform = _check_transform(camera_from_mesh)
        placed = self.vertices @ transform[:3, :3].T + transform[:3, 3]
        region = _footprint([placed], intrinsics)
        hits = _cast(self._scene, intrinsics, region, transform)
        return _assemble(hits, [self.mesh], intrinsics, region, transform[:3, :3], ambient, background)

    def occupancy(self, points: np.ndarray, *, votes: int = 1) -> np.ndarray:
        """``(N,)`` bool: which ``(N, 3)`` mesh-frame points lie inside.

        Inside means an odd number of surface crossings along a ray; with ``votes`` > 1 the
        majority of that many rays decides, which tolerates a mesh with small holes.
        """
        query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3))
        return self._scene.compute_occupancy(query, nsamples=votes).numpy() > 0.5

    def distance(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` float64 unsigned distance of ``(N, 3)`` mesh-frame points to the surface."""
        query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3))
        return self._scene.compute_distance(query).numpy().astype(np.float64)

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points ``(N, 3)`` and their outward face normals ``(N, 3)``, mesh frame."""
        query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3))
        found = self._scene.compute_closest_points(query)
        return found["points"].numpy().astype(np.float64), found["primitive_normals"].numpy().astype(np.float64)


# ---------------------------------------------------------------------------- internals


def _check_transform(transform: np.ndarray) -> np.ndarray:
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise ValueError(f"camera_from_mesh must be a 4x4 transform, got shape {transform.shape}")
    if not np.all(np.isfinite(transform)):
        raise ValueError("camera_from_mesh contains NaN or infinity")
    return transform


def _add_triangles(scene: o3d.t.geometry.RaycastingScene, vertices: np.ndarray, faces: np.ndarray) -> None:
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )


def _footprint(placed: Sequence[np.ndarray], intrinsics: CameraIntrinsics) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` pixel box (exclusive end) that holds every hit, or None if none can."""
    everything = (0, 0, intrinsics.width, intrinsics.height)
    vertices = np.concatenate([v for v in placed if len(v)]) if any(len(v) for v in placed) else np.zeros((0, 3))
    if len(vertices) == 0:
        return None
    z = vertices[:, 2]
    if np.all(z <= 0):
        return None
    if np.any(z <= _NEAR_PLANE):
        return everything
    u = intrinsics.fx * vertices[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * vertices[:, 1] / z + intrinsics.cy
    # A pixel (x, y) samples the ray through its centre, so the box is every centre between
    # the extreme projections; one pixel of slack absorbs float rounding.
    x0 = max(0, int(np.floor(u.min())) - 1)
    y0 = max(0, int(np.floor(v.min())) - 1)
    x1 = min(intrinsics.width, int(np.ceil(u.max())) + 2)
    y1 = min(intrinsics.height, int(np.ceil(v.max())) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _cast(
    scene: o3d.t.geometry.RaycastingScene,
    intrinsics: CameraIntrinsics,
    region: tuple[int, int, int, int] | None,
    camera_from_scene: np.ndarray,
) -> dict[str, np.ndarray] | None:
    """Cast the region's pixel rays (z-unit directions, so ``t_hit`` is z-depth) into the scene.

    Returns the hits as ``(h, w, ...)`` arrays over the region, plus the camera-frame ray
    directions.
    """
    if region is None:
        return None
    x0, y0, x1, y1 = region
    height, width = y1 - y0, x1 - x0
    directions = np.empty((height, width, 3), np.float32)
    directions[..., 0] = ((np.arange(x0, x1) - intrinsics.cx) / intrinsics.fx)[None, :]
    directions[..., 1] = ((np.arange(y0, y1) - intrinsics.cy) / intrinsics.fy)[:, None]
    directions[..., 2] = 1.0
    # Rays go into the scene's frame; a rotation keeps each direction's length, so the hit
    # parameter is still the camera z-depth.
    rotation = camera_from_scene[:3, :3].astype(np.float32)
    origin = (-camera_from_scene[:3, :3].T @ camera_from_scene[:3, 3]).astype(np.float32)
    rays = np.empty((height * width, 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = directions.reshape(-1, 3) @ rotation
    found = scene.cast_rays(o3d.core.Tensor(rays))
    return {
        "t_hit": found["t_hit"].numpy().reshape(height, width),
        "geometry_ids": found["geometry_ids"].numpy().reshape(height, width),
        "primitive_ids": found["primitive_ids"].numpy().reshape(height, width),
        "primitive_uvs": found["primitive_uvs"].numpy().reshape(height, width, 2),
        "primitive_normals": found["primitive_normals"].numpy().reshape(height, width, 3),
        "directions": directions,
    }


def _assemble(
    hits: dict[str, np.ndarray] | None,
    meshes: Sequence[trimesh.Trimesh],
    intrinsics: CameraIntrinsics,
    region: tuple[int, int, int, int] | None,
    camera_from_scene_rotation: np.ndarray,
    ambient: float,
    background: Sequence[int],
) -> RenderResult:
    height, width = intrinsics.shape
    depth = np.zeros((height, width), np.float32)
    normals = np.zeros((height, width, 3), np.float32)
    triangle_ids = np.full((height, width), -1, np.int64)
    instance = np.full((height, width), -1, np.int32)
    shading = np.zeros((height, width), np.float32)
    mask = np.zeros((height, width), bool)
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = np.asarray(background, dtype=np.uint8)
    colours = [_colour_source(mesh) for mesh in meshes]
    has_colour = tuple(c is not None for c in colours)
    if hits is None or region is None:
        return RenderResult(depth, normals, mask, triangle_ids, instance, shading, rgb, has_colour)

    # Whole-region array operations (no per-hit gathers): the region is what was cast anyway.
    x0, y0, x1, y1 = region
    window = (slice(y0, y1), slice(x0, x1))
    hit = (hits["geometry_ids"] != _INVALID) & np.isfinite(hits["t_hit"])
    direction = hits["directions"]
    normal = hits["primitive_normals"] @ camera_from_scene_rotation.T.astype(np.float32)
    # Turn normals to face the camera: a viewer can only see a surface from its near side.
    facing = np.einsum("hwc,hwc->hw", normal, direction)
    normal *= np.where(facing > 0, -1.0, 1.0).astype(np.float32)[..., None]
    normal[~hit] = 0.0
    cosine = np.where(hit, np.abs(facing) / np.sqrt(np.einsum("hwc,hwc->hw", direction, direction)), 0.0)

    mask[window] = hit
    depth[window] = np.where(hit, hits["t_hit"], 0.0)
    normals[window] = normal
    triangle_ids[window] = np.where(hit, hits["primitive_ids"].astype(np.int64), -1)
    geometry = np.where(hit, hits["geometry_ids"].astype(np.int64), -1).astype(np.int32)
    instance[window] = geometry
    shading[window] = cosine

    albedo = np.empty((y1 - y0, x1 - x0, 3), np.float32)
    albedo[:] = _GREY
    for k, source in enumerate(colours):
        if source is None:
            continue
        mine = geometry == k
        albedo[mine] = _interpolate_colour(
            meshes[k],
            source,
            hits["primitive_ids"][mine].astype(np.int64),
            hits["primitive_uvs"][mine].astype(np.float64),
        )
    lit = albedo * (ambient + (1.0 - ambient) * cosine)[..., None]
    region_rgb = rgb[window]
    region_rgb[hit] = np.clip(np.rint(lit[hit]), 0, 255).astype(np.uint8)
    return RenderResult(depth, normals, mask, triangle_ids, instance, shading, rgb, has_colour)


def _colour_source(mesh: trimesh.Trimesh) -> str | None:
    """``"vertex"``, ``"face"`` or None: where the mesh keeps its colours (textures are baked)."""
    kind = getattr(mesh.visual, "kind", None)
    if kind in ("vertex", "face"):
        return kind
    if kind == "texture":
        return "texture"
    return None


def _interpolate_colour(mesh: trimesh.Trimesh, source: str, triangles: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float colour at hit points given their triangles and barycentric ``(u, v)``."""
    from trimesh.visual import ColorVisuals, TextureVisuals

    visual = mesh.visual
    if source == "texture":
        assert isinstance(visual, TextureVisuals)  # the kind "texture" is TextureVisuals' kind
        vertex_colours = np.asarray(visual.to_color().vertex_colors, dtype=np.float64)[:, :3]
    else:
        assert isinstance(visual, ColorVisuals)  # the kinds "face" and "vertex" are ColorVisuals' kinds
        if source == "face":
            return np.asarray(visual.face_colors, dtype=np.float64)[triangles, :3]
        vertex_colours = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3]
    corners = np.asarray(mesh.faces)[triangles]
    # Open3D's barycentrics: hit = (1 - u - v) * A + u * B + v * C.
    weights = np.stack([1.0 - uvs[:, 0] - uvs[:, 1], uvs[:, 0], uvs[:, 1]], axis=1)
    return np.einsum("nk,nkc->nc", weights, vertex_colours[corners])
