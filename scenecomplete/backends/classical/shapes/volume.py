"""The voxel setting every family shares: the grid around an object, what the camera saw of it,
and the closed mesh of an occupancy.

:func:`observe` builds an :class:`Observation` once per object (grid in the support frame,
cleaned points, the free-space label and penetration depth of every voxel, the amodal cone);
each family proposes a ``(nx, ny, nz)`` bool occupancy; :func:`finish_occupancy` makes it
consistent with the observation (no volume in seen-empty space or below the table, the observed
surface always inside, one solid piece) and :func:`occupancy_to_mesh` closes it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from scenecomplete.backends.classical.shapes.floor import floor_heights
from scenecomplete.backends.classical.shapes.freespace import FreeSpace
from scenecomplete.backends.classical.shapes.grid import VoxelGrid as VoxelGrid
from scenecomplete.backends.classical.shapes.support import SupportFrame, support_frame
from scenecomplete.backends.classical.shapes.thickness import beyond_reach, reach_ratio
from scenecomplete.errors import LimitExceeded


@dataclass(frozen=True, eq=False)
class Observation:
    """One object's observation, expressed in its voxel grid.

    Attributes:
        frame: the support frame.
        grid: the voxel grid (in the support frame).
        points: ``(N, 3)`` cleaned observed points, frame coordinates, metres.
        free: ``(nx, ny, nz)`` bool, voxels the camera saw empty.
        free_depth: ``(nx, ny, nz)`` float, metres a voxel lies inside seen-empty space
            (0 outside it): a smooth penalty for shapes that bulge into it.
        in_amodal: ``(nx, ny, nz)`` bool, voxels whose centre projects inside the amodal mask.
        observed: ``(nx, ny, nz)`` bool, voxels holding observed points.
        floor: ``(nx, ny)`` metres, per grid column the height of what the object rests on:
            0 (the table) except under the object where another object's surface lies below
            it (the object is stacked on, or leans on, that one), and everywhere the support
            height when the whole object rests on others (see ``_support_height``).
        voxel_pixels: ``(nx * ny * nz,)`` int, the flat image pixel (``v * W + u``) each voxel
            centre projects to, -1 outside the image; lets :meth:`with_amodal` re-project
            another amodal mask without recomputing anything else.
        beyond: ``(nx, ny, nz)`` bool or None, voxels farther behind the seen surface than the
            local thickness prior allows (:mod:`.thickness`); the finished shape leaves them out.
        reach: ``(nx, ny, nz)`` float32 or None, each voxel's distance behind the seen surface
            in units of the thickness prior's reach (0 where none applies): a hypothesis that
            scales the prior by ``s`` leaves out ``reach > s`` instead of ``beyond``.
        behind_skin: ``(nx, ny, nz)`` bool or None, voxels right behind another object's seen
            surface (its body); part of ``beyond``, and kept out whatever the reach scale.
        see_through: fraction of the object's filled silhouette through which the camera sees
            what lies behind it (:func:`.shell.see_through_fraction`; 0 when not measured).
        seen_into: fraction of the object's visible interior lying well behind the plane of its
            silhouette's edge (:func:`.shell.seen_into_fraction`; 0 when not measured).
        memo: results that depend only on the above (a family's fits), shared by every
            observation derived from this one by :meth:`with_amodal` (the seeds of one object).
    """

    frame: SupportFrame
    grid: VoxelGrid
    points: np.ndarray
    free: np.ndarray
    free_depth: np.ndarray
    in_amodal: np.ndarray
    observed: np.ndarray
    floor: np.ndarray
    voxel_pixels: np.ndarray | None = None
    beyond: np.ndarray | None = None
    reach: np.ndarray | None = None
    behind_skin: np.ndarray | None = None
    see_through: float = 0.0
    seen_into: float = 0.0
    memo: dict = field(default_factory=dict, repr=False)

    def with_amodal(self, amodal_mask: np.ndarray) -> Observation:
        """The same observation with another ``(H, W)`` amodal mask (the memo is shared)."""
        if self.voxel_pixels is None:
            raise ValueError("this observation cannot re-project an amodal mask (no voxel_pixels)")
        flat = np.asarray(amodal_mask, dtype=bool).ravel()
        inside = self.voxel_pixels >= 0
        hit = np.zeros(len(self.voxel_pixels), bool)
        hit[inside] = flat[self.voxel_pixels[inside]]
        return dataclasses.replace(self, in_amodal=hit.reshape(self.grid.shape))

    @property
    def bottom(self) -> float:
        """Height of the lowest observed part (2nd percentile of the points), metres."""
        return float(np.quantile(self.points[:, 2], 0.02))

    @property
    def top(self) -> float:
        """Height of the object's top (98th percentile of the points), metres."""
        return float(np.quantile(self.points[:, 2], 0.98))

    def free_penetration(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` metres that ``(N, 3)`` frame points lie inside seen-empty space (trilinear)."""
        return ndimage.map_coordinates(
            self.free_depth, self.grid.continuous_index(points), order=1, mode="constant", cval=0.0
        )


def clean_points(
    points: np.ndarray, frame: SupportFrame, *, min_height: float = 0.004, max_points: int = 4000
) -> np.ndarray:
    """Drop table leakage and outliers from ``(N, 3)`` frame points; returns ``(M, 3)``.

    At most ``max_points`` (a fixed random subset) are kept.
    Points within ``min_height`` of the table are the table seen through the mask's border; a
    point whose mean distance to its 8 nearest neighbours is far above the typical one is a
    flying pixel of a depth edge.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) > max_points:
        # A few thousand points describe a tabletop object at the grid's resolution.
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    if frame.has_table and (pts[:, 2] > min_height).sum() >= 10:
        pts = pts[pts[:, 2] > min_height]
    if len(pts) >= 20:
        distances, _ = cKDTree(pts).query(pts, k=9)
        spread = distances[:, 1:].mean(axis=1)
        limit = np.median(spread) + 3.0 * 1.4826 * np.median(np.abs(spread - np.median(spread)))
        pts = pts[spread <= max(limit, 1e-4)]
    return pts


def observe(
    points: np.ndarray,
    table_plane: np.ndarray | None,
    free_space: FreeSpace,
    amodal_mask: np.ndarray,
    *,
    cells_across: int = 36,
    voxel_range: tuple[float, float] = (0.0025, 0.008),
    back_extent: float = 0.8,
    other_points: np.ndarray | None = None,
    other_labels: np.ndarray | None = None,
    ray_reach: np.ndarray | None = None,
    neighbour_skin: np.ndarray | None = None,
    see_through: float = 0.0,
    seen_into: float = 0.0,
    max_voxels: int | None = None,
    name: str = "object",
) -> Observation:
    """Build an object's :class:`Observation`.

    Args:
        points: ``(N, 3)`` camera-frame partial cloud, metres (N >= 10 after cleaning).
        table_plane: ``(4,)`` support plane or None.
        free_space: the frame's free-space model.
        amodal_mask: ``(H, W)`` bool amodal silhouette.
        cells_across: voxels along the object's largest observed dimension.
        voxel_range: ``(min, max)`` voxel edge, metres.
        back_extent: how far the grid reaches behind the observed points (away from the
            camera), as a multiple of the object's largest observed dimension; the hidden back
            can be no deeper than this.
        other_points: ``(M, 3)`` camera-frame points of the other objects, for the floor
            (what this object is stacked on); None: the table is the floor everywhere.
        other_labels: ``(M,)`` which other object each of ``other_points`` belongs to: only an
            object whose top is not above this one's bottom can carry it all
            (:func:`_support_height`); None: every point may be a support.
        ray_reach: ``(H, W)`` metres the object may reach behind the seen surface
            (:func:`~.thickness.ray_reach`); None: no thickness prior.
        neighbour_skin: ``(H, W)`` metres behind the seen surface that belong to another
            object (its body right behind its seen surface), 0 where none: no shape may
            occupy them. None: nothing is excluded.
        see_through: fraction of the object's filled silhouette the camera sees through
            (kept in the observation for the thin-walled test).
        seen_into: fraction of the visible interior behind the silhouette edge's plane (ditto).
        max_voxels: the most voxels the grid may have; a larger grid is refused before any of
            it is allocated (the grid's arrays cost about 100 bytes a voxel). None: no limit.
        name: what the points are, for the message of that refusal.

    Raises:
        LimitExceeded: the grid would be larger than ``max_voxels``.
    """
    frame, local = _local_points(points, table_plane)
    grid = _grid_around(local, frame, cells_across, voxel_range, back_extent, max_voxels, name)
    voxel_pixels, voxel_depth, free, free_depth, in_amodal = _camera_view(grid, frame, free_space, amodal_mask)
    observed = np.zeros(grid.shape, bool)
    idx, inside = grid.index(local)
    observed[tuple(idx[inside].T)] = True
    seen_depth = free_space.seen_depth
    beyond, ratio, behind = _reach_limits(voxel_pixels, voxel_depth, seen_depth, ray_reach, neighbour_skin, observed)
    floor = np.zeros(grid.shape[:2])
    if other_points is not None and len(other_points) and frame.has_table:
        floor = floor_heights(local, frame.to_local(other_points), other_labels, observed, grid)
    return Observation(
        frame=frame,
        grid=grid,
        points=local,
        free=free,
        free_depth=free_depth,
        in_amodal=in_amodal,
        observed=observed,
        floor=floor,
        voxel_pixels=voxel_pixels.astype(np.int32),
        beyond=beyond,
        reach=ratio,
        behind_skin=behind,
        see_through=see_through,
        seen_into=seen_into,
    )


def _local_points(points: np.ndarray, table_plane: np.ndarray | None) -> tuple[SupportFrame, np.ndarray]:
    """The support frame and the finite, cleaned points in it (at least 10 of them)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) < 10:
        raise ValueError(f"too few observed points to complete a shape ({len(points)})")
    frame = support_frame(points, table_plane)
    local = clean_points(frame.to_local(points), frame)
    if len(local) < 10:
        raise ValueError(f"too few observed points to complete a shape ({len(local)} after cleaning)")
    return frame, local


def _grid_around(
    local: np.ndarray, frame: SupportFrame, cells_across: int, voxel_range: tuple[float, float],
    back_extent: float, max_voxels: int | None, name: str,
) -> VoxelGrid:
    """The grid over the observed points, the hidden back and a margin (see :func:`observe`)."""
    low, high = np.quantile(local, 0.005, axis=0), np.quantile(local, 0.995, axis=0)
    low, high = np.minimum(low, local.min(axis=0)), np.maximum(high, local.max(axis=0))
    size = float(np.max(high - low))
    voxel = float(np.clip(size / cells_across, *voxel_range))
    pad = 2 * voxel + 0.1 * size
    lower = np.array([low[0] - pad, low[1] - pad - 0.15 * size, 0.5 * voxel if frame.has_table else low[2] - pad])
    upper = np.array([high[0] + back_extent * size + pad, high[1] + pad + 0.15 * size, high[2] + pad])
    shape = tuple(int(n) for n in np.ceil((upper - lower) / voxel).astype(int) + 1)
    count = int(np.prod(np.array(shape, dtype=np.float64)))
    if max_voxels is not None and count > max_voxels:
        raise LimitExceeded(
            name,
            f"its voxel grid would be {shape[0]}x{shape[1]}x{shape[2]} ({count / 1e6:.1f} million voxels of "
            f"{voxel * 1000:.1f} mm), over the limit of {max_voxels / 1e6:.1f} million (generate.max_voxels): "
            f"the observed points span {size:.2f} m",
        )
    return VoxelGrid(origin=lower, voxel=voxel, shape=shape)  # type: ignore[arg-type]


def _camera_view(
    grid: VoxelGrid, frame: SupportFrame, free_space: FreeSpace, amodal_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the camera says of each voxel: ``(pixel, depth, free, free_depth, in_amodal)``."""
    centers_cam = frame.to_camera(grid.centers().reshape(-1, 3))
    voxel_pixels, voxel_depth = free_space.pixels(centers_cam)
    free = free_space.is_free(centers_cam).reshape(grid.shape)
    del centers_cam
    # Distance into the seen-empty region, so a fit feels how far it bulges into it.
    free_depth = (ndimage.distance_transform_edt(free) * grid.voxel).astype(np.float32)
    in_amodal = np.zeros(len(voxel_pixels), bool)
    in_amodal[voxel_pixels >= 0] = np.asarray(amodal_mask, dtype=bool).ravel()[voxel_pixels[voxel_pixels >= 0]]
    return voxel_pixels, voxel_depth, free, free_depth, in_amodal.reshape(grid.shape)

def _reach_limits(
    voxel_pixels: np.ndarray, voxel_depth: np.ndarray, seen_depth: np.ndarray,
    ray_reach: np.ndarray | None, skin: np.ndarray | None, observed: np.ndarray,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """``(beyond, reach, behind_skin)`` of the :class:`Observation`; each None without its prior."""
    beyond, ratio, behind = None, None, None
    if ray_reach is not None:
        beyond = beyond_reach(voxel_pixels, voxel_depth, seen_depth, ray_reach, observed)
        ratio = reach_ratio(voxel_pixels, voxel_depth, seen_depth, ray_reach, observed)
    if skin is not None:
        # The unobserved voxels inside another object's body right behind its seen surface.
        inside_image = voxel_pixels >= 0
        behind = np.zeros(len(voxel_pixels), bool)
        pixels = voxel_pixels[inside_image]
        seen = seen_depth.ravel()[pixels]
        thickness = skin.ravel()[pixels]
        gap = voxel_depth[inside_image] - seen
        behind[inside_image] = (thickness > 0) & (seen > 0) & (gap > 0) & (gap < thickness)
        behind = behind.reshape(observed.shape) & ~observed
        beyond = behind if beyond is None else beyond | behind
    return beyond, ratio, behind

def finish_occupancy(
    occupancy: np.ndarray, observation: Observation, *, grow: int = 0, grow_back: int = 0, reach_scale: float = 1.0
) -> np.ndarray:
    """Make a family's proposal consistent with the observation; ``(nx, ny, nz)`` bool.

    With ``grow``, the proposal is first dilated by that many voxels: only its hidden side
    keeps the growth (the seen side is carved back), which errs on the side of a back that
    reaches too far rather than not far enough. A negative ``grow_back`` peels that many voxels
    off the proposal's back (the side facing away from the camera) instead. Seen-empty voxels are removed, and so is everything below the floor (the table is the
    grid's bottom, and where the object is stacked on another, that one's surface),
    voxels holding observed points are added, cavities are filled, and only the pieces that
    touch the observed surface are kept (a carve can cut off slivers that belong to nothing).
    ``reach_scale`` scales the thickness prior's reach (1: the prior as it is).
    """
    _, _, zs = observation.grid.axes()
    above_floor = zs[None, None, :] >= observation.floor[:, :, None]
    allowed = ~observation.free & above_floor
    if reach_scale != 1.0 and observation.reach is not None:
        allowed &= ~(observation.reach > reach_scale)
        if observation.behind_skin is not None:
            allowed &= ~observation.behind_skin
    elif observation.beyond is not None:
        allowed &= ~observation.beyond
    if grow > 0:
        occupancy = ndimage.binary_dilation(occupancy, iterations=grow)
    if grow_back > 0:
        occupancy = _dilate_along_view(occupancy, observation, grow_back)
    elif grow_back < 0:
        occupancy = _erode_along_view(occupancy, observation, -grow_back)
    occ = (occupancy & allowed) | observation.observed
    # Filling cavities must not bring back what was carved.
    occ = (ndimage.binary_fill_holes(occ) & allowed) | observation.observed
    labels, count = ndimage.label(occ)
    if count > 1:
        touching = np.unique(labels[observation.observed & occ])
        touching = touching[touching > 0]
        if touching.size == 0:
            touching = np.array([np.argmax(np.bincount(labels.ravel())[1:]) + 1])
        sizes = ndimage.sum(occ, labels, touching)
        # Small pieces of the observed surface (stray points) do not deserve a body.
        keep = touching[sizes >= 0.05 * sizes.max()]
        occ = np.isin(labels, keep)
    return occ


def _view_ray(observation: Observation) -> np.ndarray:
    """The camera's mean viewing ray through the object, a unit vector in the support frame."""
    ray = np.median(observation.points, axis=0) - observation.frame.camera_center
    return ray / max(np.linalg.norm(ray), 1e-9)


def _shifted(occupancy: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``occupancy`` moved by the integer voxel offset ``shift`` (what moves out is dropped)."""
    moved = np.zeros_like(occupancy)
    src = tuple(slice(max(0, -d), occupancy.shape[i] - max(0, d)) for i, d in enumerate(shift))
    dst = tuple(slice(max(0, d), occupancy.shape[i] - max(0, -d)) for i, d in enumerate(shift))
    moved[dst] = occupancy[src]
    return moved


def _dilate_along_view(occupancy: np.ndarray, observation: Observation, voxels: int) -> np.ndarray:
    """Extend an occupancy by ``voxels`` along the camera's mean viewing ray through the object."""
    ray = _view_ray(observation)
    out = occupancy.copy()
    for step in range(1, voxels + 1):
        out |= _shifted(occupancy, np.round(ray * step).astype(int))
    return out


def _erode_along_view(occupancy: np.ndarray, observation: Observation, voxels: int) -> np.ndarray:
    """Peel ``voxels`` layers off the back of an occupancy: a voxel stays only if the voxel
    ``step`` further along the viewing ray is occupied too (the seen side is restored later)."""
    ray = _view_ray(observation)
    out = occupancy.copy()
    for step in range(1, voxels + 1):
        out &= _shifted(occupancy, -np.round(ray * step).astype(int))
    return out


def occupancy_to_mesh(
    occupancy: np.ndarray,
    observation: Observation,
    *,
    smoothing_iterations: int = 3,
    max_faces: int = 6000,
    snap: bool = True,
    inflate: float = 0.0,
) -> trimesh.Trimesh:
    """The closed mesh of an occupancy, in the camera frame, metres.

    Marching cubes on the zero-padded grid always gives a closed surface; Taubin smoothing
    (which keeps the volume) takes off the voxel staircase; vertices pushed below the table
    by smoothing are put back on it. Large meshes are decimated while that keeps them closed.
    With ``snap``, the surface the camera saw is moved onto the observed points
    (:func:`snap_to_points`): a voxel that holds a point is wholly occupied, which alone puts
    the seen surface half a voxel in front of where the points are.
    """
    if not occupancy.any():
        raise ValueError("empty occupancy: nothing to mesh")
    mesh = _closed_surface(occupancy, observation, smoothing_iterations, max_faces, 0.7)
    if not mesh.is_watertight:
        # A stronger blur removes the remaining pinch points (two voxels touching at an edge).
        mesh = _closed_surface(ndimage.binary_closing(occupancy), observation, 0, None, 1.2)
    if not mesh.is_watertight:
        raise RuntimeError("marching cubes produced an open surface")
    if mesh.volume < 0:
        mesh.invert()
    if snap:
        snap_to_points(mesh, observation)
    if inflate > 0:
        moved = np.asarray(mesh.vertices) + inflate * np.asarray(mesh.vertex_normals)
        if observation.frame.has_table:
            moved[:, 2] = np.maximum(moved[:, 2], 0.0)
        mesh.vertices = moved
    mesh.apply_transform(observation.frame.matrix)
    return mesh


def snap_to_points(
    mesh: trimesh.Trimesh,
    observation: Observation,
    *,
    radius: float = 1.5,
    max_shift: float = 1.0,
    neighbours: int = 8,
    smoothing: int = 2,
) -> None:
    """Move the camera-facing vertices of a closed mesh (support frame, outward normals) onto
    the observed points, in place.

    A vertex with at least 3 observed points within ``radius`` voxels is moved along its normal
    by their mean signed offset (weighted by how close each is to the normal line), at most
    ``max_shift`` voxels; the shifts are then averaged over the mesh's edges ``smoothing``
    times, so a noisy point does not raise a bump and the seen part blends into the rest.
    Vertices facing away from the camera stay: a thin object's far side is not the seen one.
    """
    voxel = observation.grid.voxel
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    towards_camera = observation.frame.camera_center - vertices
    facing = np.einsum("ij,ij->i", towards_camera, normals) > 0
    if not facing.any() or len(observation.points) < 3:
        return
    tree = cKDTree(observation.points)
    index = np.flatnonzero(facing)
    distance, nearest = tree.query(vertices[index], k=neighbours, distance_upper_bound=radius * voxel)
    found = np.isfinite(distance)
    nearest = np.where(found, nearest, 0)
    offset = observation.points[nearest] - vertices[index][:, None, :]
    along = np.einsum("ijk,ik->ij", offset, normals[index])
    lateral2 = np.maximum(0.0, np.einsum("ijk,ijk->ij", offset, offset) - along**2)
    weight = np.where(found, np.exp(-lateral2 / (2.0 * (0.75 * voxel) ** 2)), 0.0)
    enough = found.sum(axis=1) >= 3
    total = weight.sum(axis=1)
    shift = np.zeros(len(vertices))
    mean = (weight * along).sum(axis=1) / np.maximum(total, 1e-12)
    shift[index[enough]] = np.clip(mean[enough], -max_shift * voxel, max_shift * voxel)
    if smoothing > 0:
        edges = np.asarray(mesh.edges_unique)
        degree = np.bincount(edges.ravel(), minlength=len(vertices)).astype(np.float64)
        for _ in range(smoothing):
            summed = np.bincount(edges[:, 0], shift[edges[:, 1]], len(vertices))
            summed += np.bincount(edges[:, 1], shift[edges[:, 0]], len(vertices))
            shift = 0.5 * shift + 0.5 * summed / np.maximum(degree, 1.0)
    moved = vertices + shift[:, None] * normals
    if observation.frame.has_table:
        moved[:, 2] = np.maximum(moved[:, 2], 0.0)
    mesh.vertices = moved


def _closed_surface(
    occupancy: np.ndarray, observation: Observation, smoothing_iterations: int, max_faces: int | None, blur: float
) -> trimesh.Trimesh:
    grid = observation.grid
    # Only the occupied part of the grid is meshed (the grid reaches far behind most objects).
    occupied = np.nonzero(occupancy.any(axis=(1, 2)))[0], np.nonzero(occupancy.any(axis=(0, 2)))[0]
    lower = np.array([occupied[0][0], occupied[1][0], np.nonzero(occupancy.any(axis=(0, 1)))[0][0]])
    upper = np.array([occupied[0][-1], occupied[1][-1], np.nonzero(occupancy.any(axis=(0, 1)))[0][-1]]) + 1
    cropped = occupancy[lower[0] : upper[0], lower[1] : upper[1], lower[2] : upper[2]]
    padded = np.pad(cropped.astype(np.float32), 3)
    # A binary field puts the saddle of an ambiguous cube face exactly on the iso-level, where
    # marching cubes joins two sheets in a non-manifold edge; a slight blur breaks those ties
    # (and rounds the voxel staircase).
    field = ndimage.gaussian_filter(padded, sigma=blur, mode="constant")
    vertices, faces, _, _ = marching_cubes(field, level=0.5, allow_degenerate=False)
    local = (vertices - 3.0 + lower) * grid.voxel + grid.origin
    if observation.frame.has_table:
        local[:, 2] = np.maximum(local[:, 2], 0.0)
    mesh = trimesh.Trimesh(local, faces[:, ::-1], process=True)
    if smoothing_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=smoothing_iterations)
        if observation.frame.has_table:
            mesh.vertices[:, 2] = np.maximum(mesh.vertices[:, 2], 0.0)
    if max_faces is not None and len(mesh.faces) > max_faces:
        mesh = _decimate_closed(mesh, max_faces)
    return mesh


def _decimate_closed(mesh: trimesh.Trimesh, target_faces: int) -> trimesh.Trimesh:
    import open3d as o3d

    o3d_mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces)
    )
    out = o3d_mesh.simplify_quadric_decimation(target_number_of_triangles=target_faces)
    decimated = trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.triangles), process=True)
    # Quadric collapse can pinch a thin part into a non-manifold edge: then keep the original.
    return decimated if decimated.is_watertight and decimated.is_winding_consistent else mesh
