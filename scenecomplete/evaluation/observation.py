"""Metrics that need no ground truth: agreement of a reconstruction with the frame it came from.

For real frames (no GT meshes), given the observed depth, the camera, the objects' masks and the
reconstructed meshes placed in the camera frame (OpenCV: x right, y down, z forward; metres):

(a) **surface agreement**: the fraction of observed object points (the depth back-projected
    under the object masks) whose distance to the reconstruction's surface is within
    ``surface_tol`` (5 mm). Scene level: points of all masks against all meshes; per object:
    points of mask ``i`` against mesh ``i``.
(b) **free-space violation**: reconstructed volume in space the camera saw as empty. A point
    inside the reconstruction lies in front of the observed surface, on rays the sensor saw
    through, when the four pixels around its projection all have valid depth more than
    ``free_space_margin`` beyond the point's own depth (:func:`free_space_mask`). Reported as a
    volume (m³) and as a fraction of the reconstructed volume. Points that project outside the
    image, behind the camera, or next to pixels without depth are not counted (unknown space).
(c) **interpenetration**: the volume (m³) inside two reconstructed objects at once, per pair,
    and the volume of each object below the table plane.
(d) **depth disagreement**: the reconstruction rendered from the camera against the observed
    depth, over the valid pixels of the object masks: the mean of ``|rendered - observed|``
    clipped at ``depth_truncation`` (3 cm), a pixel the render misses counting that much
    (metres; scene level and per object).

Volumes are Monte-Carlo estimates from uniform samples in the reconstruction's bounding box,
with inside tests as in :mod:`scenecomplete.evaluation.volume`; each comes with its standard
error ``V_box sqrt(p (1 - p) / N)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from scenecomplete.errors import InputError
from scenecomplete.evaluation._checks import (
    RngLike,
    as_depth,
    as_masks,
    as_meshes,
    as_plane,
    as_rng,
    count,
    positive,
)
from scenecomplete.evaluation.volume import inside_matrix, joint_bounds, occupancies, sample_box
from scenecomplete.geometry.camera import backproject, project
from scenecomplete.model import CameraIntrinsics

_CHUNK = 1 << 18


def _mc_volume(k: int, n: int, box_volume: float) -> tuple[float, float]:
    """Volume and its standard error from ``k`` of ``n`` uniform samples in a box."""
    p = k / n
    return box_volume * p, box_volume * float(np.sqrt(p * (1 - p) / n))


@dataclass(frozen=True)
class Interpenetration:
    """Overlap of reconstructed objects with each other and with the table (Monte Carlo).

    Attributes:
        pairwise: ``(M, M)`` symmetric, m³; ``[i, j]`` volume inside both objects ``i`` and ``j``
            (diagonal: each object's own volume).
        below_table: ``(M,)`` m³ of each object below the table plane (zeros without a plane).
        total_pairwise: sum of the upper triangle of ``pairwise`` (m³).
        total_below_table: sum of ``below_table`` (m³).
        stderr_pairwise: ``(M, M)`` standard errors of ``pairwise``, m³.
        n_samples: uniform samples drawn in the joint bounding box.
    """

    pairwise: np.ndarray
    below_table: np.ndarray
    total_pairwise: float
    total_below_table: float
    stderr_pairwise: np.ndarray
    n_samples: int


def _interpenetration_counts(
    inside: np.ndarray, points: np.ndarray, plane: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    f = inside.astype(np.float32)
    pair = f @ f.T
    if plane is None:
        below = np.zeros(len(inside))
    else:
        under = points @ plane[:3] + plane[3] < 0
        below = (inside & under[None, :]).sum(axis=1).astype(np.float64)
    return pair.astype(np.float64), below


def _finish_interpenetration(
    pair_k: np.ndarray, below_k: np.ndarray, n: int, box_volume: float
) -> Interpenetration:
    p = pair_k / n
    pairwise = box_volume * p
    stderr = box_volume * np.sqrt(p * (1 - p) / n)
    below = box_volume * below_k / n
    iu = np.triu_indices(len(pairwise), k=1)
    return Interpenetration(
        pairwise=pairwise,
        below_table=below,
        total_pairwise=float(pairwise[iu].sum()),
        total_below_table=float(below.sum()),
        stderr_pairwise=stderr,
        n_samples=n,
    )


def interpenetration(
    meshes: Sequence[trimesh.Trimesh],
    table_plane: np.ndarray | None = None,
    *,
    n_samples: int = 500_000,
    rng: RngLike = 0,
) -> Interpenetration:
    """Pairwise overlap volumes of closed meshes and their volume below the table plane.

    Args:
        meshes: closed meshes in one frame, metres; at least one.
        table_plane: ``(4,)`` ``n . x + d = 0`` with ``n`` pointing up (away from the table), or None.
        n_samples: uniform samples in the meshes' joint bounding box.
        rng: seed or generator.
    """
    ms = as_meshes(meshes, "meshes", require_closed=True)
    plane = None if table_plane is None else as_plane(table_plane, "table_plane")
    n_samples = count(n_samples, "n_samples")
    gen = as_rng(rng)
    bounds = joint_bounds(ms)
    occ = occupancies(ms)
    pair_k = np.zeros((len(ms), len(ms)))
    below_k = np.zeros(len(ms))
    done = 0
    while done < n_samples:
        pts = sample_box(bounds, min(_CHUNK, n_samples - done), gen)
        done += len(pts)
        pk, bk = _interpenetration_counts(inside_matrix(occ, pts), pts, plane)
        pair_k += pk
        below_k += bk
    return _finish_interpenetration(pair_k, below_k, n_samples, float(np.prod(bounds[1] - bounds[0])))


@dataclass(frozen=True)
class ObservationMetrics:
    """How well a reconstruction explains its own RGB-D frame (no ground truth used).

    Attributes:
        surface_fraction: share of observed object points within ``surface_tol`` of any
            reconstructed surface (scene level).
        surface_fraction_per_object: ``[i]`` share of mask ``i``'s points within ``surface_tol``
            of mesh ``i`` (NaN where the mask has no valid depth).
        n_observed_points: valid depth pixels under the union of the masks.
        surface_tol: the tolerance used, metres.
        free_space_volume: reconstructed volume lying in observed free space, m³.
        free_space_volume_stderr: its standard error, m³.
        free_space_fraction: ``free_space_volume / recon_volume``.
        free_space_per_object: ``(M,)`` m³ per object.
        recon_volume: volume of the union of the reconstructed objects, m³.
        free_space_margin: the margin used, metres.
        interpenetration: object-object and object-table overlap volumes.
        depth_disagreement: mean clipped ``|rendered - observed|`` depth over the masks' valid
            pixels, metres (NaN where there are none).
        depth_disagreement_per_object: ``[i]`` the same over mask ``i``'s pixels.
    """

    surface_fraction: float
    surface_fraction_per_object: tuple[float, ...]
    n_observed_points: int
    surface_tol: float
    free_space_volume: float
    free_space_volume_stderr: float
    free_space_fraction: float
    free_space_per_object: np.ndarray
    recon_volume: float
    free_space_margin: float
    interpenetration: Interpenetration
    depth_disagreement: float = float("nan")
    depth_disagreement_per_object: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        ip = self.interpenetration
        return {
            "surface_fraction": self.surface_fraction,
            "surface_fraction_per_object": list(self.surface_fraction_per_object),
            "n_observed_points": self.n_observed_points,
            "surface_tol": self.surface_tol,
            "free_space_volume": self.free_space_volume,
            "free_space_volume_stderr": self.free_space_volume_stderr,
            "free_space_fraction": self.free_space_fraction,
            "free_space_per_object": self.free_space_per_object.tolist(),
            "recon_volume": self.recon_volume,
            "free_space_margin": self.free_space_margin,
            "interpenetration_volume": ip.total_pairwise,
            "interpenetration_pairwise": ip.pairwise.tolist(),
            "below_table_volume": ip.total_below_table,
            "below_table_per_object": ip.below_table.tolist(),
            "depth_disagreement": self.depth_disagreement,
            "depth_disagreement_per_object": list(self.depth_disagreement_per_object),
        }


def _distance_scene(meshes: Sequence[trimesh.Trimesh]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(m.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(m.faces, dtype=np.uint32)),
        )
    return scene


def _surface_distance(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    pts = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_distance(pts).numpy().astype(np.float64)


def free_space_mask(
    points: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, margin: float
) -> np.ndarray:
    """``(N,)`` bool: which camera-frame points lie in space the camera saw as empty.

    A point at depth ``z`` projecting to sub-pixel ``(u, v)`` is in observed free space when all
    four pixel centres around ``(u, v)`` (``floor`` and ``floor + 1`` on each axis) are in the
    image, have valid depth, and see farther than ``z + margin``. Requiring all four makes the
    test conservative by under one pixel at depth discontinuities, so a reconstruction that
    matches the observed silhouette exactly is not charged for pixel quantisation.

    Args:
        points: ``(N, 3)`` camera frame, metres.
        depth: ``(H, W)`` metres, non-positive / non-finite = no measurement.
        intrinsics: the camera (pixel centres at integer coordinates).
        margin: metres of tolerance for sensor noise, ``>= 0``.
    """
    uv, z = project(points, intrinsics)
    out = np.zeros(len(z), dtype=bool)
    with np.errstate(invalid="ignore"):
        u0 = np.floor(uv[:, 0])
        v0 = np.floor(uv[:, 1])
        ok = (z > 0) & (u0 >= 0) & (u0 + 1 < intrinsics.width) & (v0 >= 0) & (v0 + 1 < intrinsics.height)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return out
    u0 = u0[idx].astype(np.int64)
    v0 = v0[idx].astype(np.int64)
    need = z[idx] + margin
    free = np.ones(len(idx), dtype=bool)
    for dv in (0, 1):
        for du in (0, 1):
            d = depth[v0 + dv, u0 + du]
            free &= np.isfinite(d) & (d > 0) & (d > need)
    out[idx] = free
    return out


def observation_metrics(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    object_masks: Sequence[np.ndarray] | np.ndarray,
    recon_meshes: Sequence[trimesh.Trimesh],
    table_plane: np.ndarray | None = None,
    *,
    surface_tol: float = 0.005,
    free_space_margin: float = 0.01,
    depth_truncation: float = 0.03,
    n_samples: int = 500_000,
    rng: RngLike = 0,
) -> ObservationMetrics:
    """Surface agreement, free-space violation, interpenetration and depth disagreement.

    Args:
        depth: ``(H, W)`` observed depth, metres (0 / NaN = no measurement).
        intrinsics: the depth camera.
        object_masks: ``M`` masks ``(H, W)`` bool, mask ``i`` being the observation of mesh ``i``.
        recon_meshes: ``M`` closed meshes placed in the camera frame, metres.
        table_plane: ``(4,)`` camera-frame table plane ``n . x + d = 0``, normal pointing up
            (towards the objects), or None to skip the below-table volume.
        surface_tol: distance (m) within which an observed point counts as explained.
        free_space_margin: how far (m) in front of the observed surface a point must be to count
            as a free-space violation (sensor noise tolerance).
        depth_truncation: depth errors are clipped at this (m); a missed pixel counts this much.
        n_samples: uniform samples in the reconstruction's bounding box for the volumes.
        rng: seed or generator.
    """
    if not isinstance(intrinsics, CameraIntrinsics):
        raise InputError("intrinsics", f"expected CameraIntrinsics, got {type(intrinsics).__name__}")
    depth = as_depth(depth, intrinsics.shape)
    masks = as_masks(object_masks, "object_masks", shape=intrinsics.shape)
    ms = as_meshes(recon_meshes, "recon_meshes", require_closed=True)
    if len(masks) != len(ms):
        raise InputError(
            "object_masks", f"{len(masks)} masks for {len(ms)} meshes: mask i must belong to mesh i"
        )
    plane = None if table_plane is None else as_plane(table_plane, "table_plane")
    surface_tol = positive(surface_tol, "surface_tol")
    free_space_margin = positive(free_space_margin, "free_space_margin", allow_zero=True)
    depth_truncation = positive(depth_truncation, "depth_truncation")
    n_samples = count(n_samples, "n_samples")
    # Invalid pixels as 0 for back-projection and the free-space lookups.
    clean = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    scene_fraction, per_object, n_points = _surface_agreement(clean, intrinsics, masks, ms, surface_tol)
    volumes = _volume_terms(clean, intrinsics, ms, plane, free_space_margin, n_samples, as_rng(rng))
    disagreement, disagreement_per = depth_disagreement(clean, intrinsics, masks, ms, depth_truncation)
    return ObservationMetrics(
        surface_fraction=scene_fraction,
        surface_fraction_per_object=per_object,
        n_observed_points=n_points,
        surface_tol=surface_tol,
        free_space_margin=free_space_margin,
        depth_disagreement=disagreement,
        depth_disagreement_per_object=disagreement_per,
        **volumes,
    )


def _surface_agreement(
    clean: np.ndarray, intrinsics: CameraIntrinsics, masks: np.ndarray, ms: list[trimesh.Trimesh], surface_tol: float
) -> tuple[float, tuple[float, ...], int]:
    """(a): the scene's share of explained observed points, each object's, and the point count."""
    union_pts = backproject(clean, intrinsics, np.any(masks, axis=0))
    scene_fraction = float("nan")
    if len(union_pts):
        d = _surface_distance(_distance_scene(ms), union_pts)
        scene_fraction = float(np.mean(d <= surface_tol))
    per_object = []
    for i, m in enumerate(ms):
        pts = backproject(clean, intrinsics, masks[i])
        if len(pts) == 0:
            per_object.append(float("nan"))
            continue
        per_object.append(float(np.mean(_surface_distance(_distance_scene([m]), pts) <= surface_tol)))
    return scene_fraction, tuple(per_object), len(union_pts)


def _volume_terms(
    clean: np.ndarray,
    intrinsics: CameraIntrinsics,
    ms: list[trimesh.Trimesh],
    plane: np.ndarray | None,
    free_space_margin: float,
    n_samples: int,
    gen: np.random.Generator,
) -> dict:
    """(b) free space and (c) interpenetration, on one set of samples: ObservationMetrics fields."""
    bounds = joint_bounds(ms)
    box_volume = float(np.prod(bounds[1] - bounds[0]))
    occ = occupancies(ms)
    n_inside = n_free = 0
    free_per = np.zeros(len(ms))
    pair_k = np.zeros((len(ms), len(ms)))
    below_k = np.zeros(len(ms))
    done = 0
    while done < n_samples:
        pts = sample_box(bounds, min(_CHUNK, n_samples - done), gen)
        done += len(pts)
        inside = inside_matrix(occ, pts)
        any_in = inside.any(axis=0)
        free = np.zeros(len(pts), dtype=bool)
        if any_in.any():
            free[any_in] = free_space_mask(pts[any_in], clean, intrinsics, free_space_margin)
        n_inside += int(any_in.sum())
        n_free += int(free.sum())
        free_per += (inside & free[None, :]).sum(axis=1)
        pk, bk = _interpenetration_counts(inside, pts, plane)
        pair_k += pk
        below_k += bk
    free_vol, free_se = _mc_volume(n_free, n_samples, box_volume)
    recon_vol, _ = _mc_volume(n_inside, n_samples, box_volume)
    return {
        "free_space_volume": free_vol,
        "free_space_volume_stderr": free_se,
        "free_space_fraction": n_free / n_inside if n_inside else float("nan"),
        "free_space_per_object": box_volume * free_per / n_samples,
        "recon_volume": recon_vol,
        "interpenetration": _finish_interpenetration(pair_k, below_k, n_samples, box_volume),
    }


def depth_disagreement(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    masks: np.ndarray,
    meshes: Sequence[trimesh.Trimesh],
    truncation: float = 0.03,
) -> tuple[float, tuple[float, ...]]:
    """(d): mean clipped ``|rendered - observed|`` depth (m) over the masks' valid pixels, for
    the scene and per object (mask ``i`` against the render of all meshes: what the camera
    would see there). ``depth``: ``(H, W)`` metres, 0 where invalid; ``masks``: ``(M, H, W)``."""
    from scenecomplete.geometry.render import render_meshes

    view = render_meshes(list(meshes), intrinsics) if len(meshes) else None
    valid = depth > 0
    error = np.full(depth.shape, truncation, dtype=np.float64)
    if view is not None:
        hit = view.mask & valid
        error[hit] = np.minimum(np.abs(view.depth[hit] - depth[hit]), truncation)

    def mean_over(region: np.ndarray) -> float:
        region = region & valid
        return float(error[region].mean()) if region.any() else float("nan")

    return mean_over(np.any(masks, axis=0)), tuple(mean_over(mask) for mask in masks)
