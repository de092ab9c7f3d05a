"""Volume metrics: inside tests, Monte-Carlo volume IoU (MIoU) and per-object IoU.

Inside tests use Open3D's ``RaycastingScene.compute_occupancy`` (Embree BVH, ray parity). On
this project's 2-core CPU machine it classifies 300k points against a 16k-face YCB mesh in
~0.05 s, about 10x faster than ``trimesh.Trimesh.contains`` with embreex (which agreed with it
on every point we compared), and its multi-ray voting (``rays_per_point > 1``) gave no different answer
on the YCB meshes, so a single ray is the default.

Every mesh is tested only against the samples inside its own axis-aligned bounding box, and the
union of several meshes is the logical OR of the per-mesh answers; parity is never computed over
several meshes at once, so overlapping meshes (a reconstruction's interpenetrating objects) are
counted once, as a union should be.

Units: metres, cubic metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import open3d as o3d
import trimesh

from scenecomplete.evaluation._checks import (
    RngLike,
    as_mesh,
    as_meshes,
    as_points,
    as_rng,
    check_pairs,
    count,
)

_CHUNK = 1 << 18
"""Samples are drawn and classified in chunks of this many, to bound memory."""


class MeshOccupancy:
    """Reusable inside test for one closed mesh (an Open3D raycasting scene built once).

    Args:
        mesh: a closed triangle mesh, metres.
        rays_per_point: rays per query point; ``> 1`` votes over random directions (robust to
            small holes, slower).
    """

    def __init__(self, mesh: trimesh.Trimesh, rays_per_point: int = 1) -> None:
        self.mesh = mesh
        self.bounds = np.asarray(mesh.bounds, dtype=np.float64)
        self.rays_per_point = rays_per_point
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
        )

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 3)`` points (metres) are inside the mesh."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), dtype=bool)
        if len(pts) == 0:
            return out
        lo, hi = self.bounds
        in_box = np.all((pts >= lo) & (pts <= hi), axis=1)
        idx = np.flatnonzero(in_box)
        if len(idx):
            query = o3d.core.Tensor(np.ascontiguousarray(pts[idx], dtype=np.float32))
            occ = self._scene.compute_occupancy(query, nsamples=self.rays_per_point).numpy()
            out[idx] = occ > 0.5
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` unsigned distance, metres, from each of the ``(N, 3)`` points to the surface."""
        pts = np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=np.float32)
        return self._scene.compute_distance(o3d.core.Tensor(pts)).numpy().astype(np.float64)


def occupancies(meshes: Sequence[trimesh.Trimesh], rays_per_point: int = 1) -> list[MeshOccupancy]:
    """One :class:`MeshOccupancy` per mesh."""
    return [MeshOccupancy(m, rays_per_point) for m in meshes]


def contains(mesh: trimesh.Trimesh, points: np.ndarray, *, rays_per_point: int = 1) -> np.ndarray:
    """``(N,)`` bool: which of the ``(N, 3)`` points (metres) lie inside the closed ``mesh``."""
    mesh = as_mesh(mesh, "mesh")
    pts = as_points(points, "points", min_count=0)
    return MeshOccupancy(mesh, count(rays_per_point, "rays_per_point")).contains(pts)


def inside_matrix(occ: Sequence[MeshOccupancy], points: np.ndarray) -> np.ndarray:
    """``(M, N)`` bool: ``[i, j]`` is whether point ``j`` is inside mesh ``i``."""
    return np.stack([o.contains(points) for o in occ]) if occ else np.zeros((0, len(points)), dtype=bool)


def joint_bounds(meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """``(2, 3)`` axis-aligned box ``[min, max]`` (metres) enclosing every mesh."""
    b = np.stack([np.asarray(m.bounds, dtype=np.float64) for m in meshes])
    return np.stack([b[:, 0].min(axis=0), b[:, 1].max(axis=0)])


def sample_box(bounds: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` points uniform in the axis-aligned box ``bounds = [min, max]`` (metres)."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    return lo + (hi - lo) * rng.random((n, 3))


def binomial_stderr(p: float, n: int) -> float:
    """Standard error ``sqrt(p (1 - p) / n)`` of a proportion ``p`` estimated from ``n`` trials."""
    if n <= 0:
        return float("nan")
    return float(np.sqrt(max(p * (1.0 - p), 0.0) / n))


@dataclass(frozen=True)
class VolumeIoU:
    """A Monte-Carlo volume IoU.

    Attributes:
        iou: ``|GT ∩ R| / |GT ∪ R|`` estimated from uniform samples in the joint bounding box.
        stderr: its Monte-Carlo standard error. Given the ``n_union`` samples that fall in the
            union, the intersection count is binomial with rate ``iou``, so the error is
            ``sqrt(iou (1 - iou) / n_union)`` (the delta-method error of the ratio estimator to
            first order). 0 when every union sample agrees (``iou`` is 0 or 1).
        n_samples: samples drawn in the box.
        n_union, n_intersection: samples inside the union / the intersection.
        box_volume: volume of the sampled box, m³.
        volume_gt, volume_recon, volume_intersection: Monte-Carlo volumes, m³.
    """

    iou: float
    stderr: float
    n_samples: int
    n_union: int
    n_intersection: int
    box_volume: float
    volume_gt: float
    volume_recon: float
    volume_intersection: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _mc_iou(
    gt_occ: Sequence[MeshOccupancy],
    rec_occ: Sequence[MeshOccupancy],
    bounds: np.ndarray,
    n_samples: int,
    rng: np.random.Generator,
) -> VolumeIoU:
    box_volume = float(np.prod(bounds[1] - bounds[0]))
    n_gt = n_rec = n_int = n_uni = 0
    done = 0
    while done < n_samples:
        pts = sample_box(bounds, min(_CHUNK, n_samples - done), rng)
        done += len(pts)
        g = inside_matrix(gt_occ, pts).any(axis=0)
        r = inside_matrix(rec_occ, pts).any(axis=0)
        n_gt += int(g.sum())
        n_rec += int(r.sum())
        n_int += int((g & r).sum())
        n_uni += int((g | r).sum())
    iou = n_int / n_uni if n_uni else float("nan")
    cell = box_volume / n_samples
    return VolumeIoU(
        iou=float(iou),
        stderr=binomial_stderr(iou, n_uni) if n_uni else float("nan"),
        n_samples=n_samples,
        n_union=n_uni,
        n_intersection=n_int,
        box_volume=box_volume,
        volume_gt=n_gt * cell,
        volume_recon=n_rec * cell,
        volume_intersection=n_int * cell,
    )


def volume_iou(
    gt_meshes: Sequence[trimesh.Trimesh],
    recon_meshes: Sequence[trimesh.Trimesh],
    *,
    n_samples: int = 1_000_000,
    rng: RngLike = 0,
    rays_per_point: int = 1,
    require_closed: bool = True,
) -> VolumeIoU:
    """Scene MIoU: volume IoU between the union of GT meshes and the union of reconstructed ones.

    ``n_samples`` points are drawn uniformly in the joint axis-aligned bounding box of all meshes
    (both sets); each is classified inside/outside each union (a point is in a union when it is
    inside any of its meshes). IoU = (#inside both) / (#inside either).

    Args:
        gt_meshes: ground-truth objects placed in one frame (metres), closed surfaces; at least one.
        recon_meshes: reconstructed objects in the same frame; may be empty (IoU 0).
        n_samples: uniform samples in the joint box (1e6 gives a standard error of ~0.002-0.005
            on a 5-object tabletop scene).
        rng: seed or generator; the result is a deterministic function of it.
        rays_per_point: rays per inside test (see :class:`MeshOccupancy`).
        require_closed: reject meshes with boundary edges (an open surface has no inside).

    Returns:
        :class:`VolumeIoU`; ``iou`` is NaN only if both unions are empty of samples.
    """
    gt = as_meshes(gt_meshes, "gt_meshes", require_closed=require_closed)
    rec = as_meshes(recon_meshes, "recon_meshes", allow_empty=True, require_closed=require_closed)
    n_samples = count(n_samples, "n_samples")
    bounds = joint_bounds(gt + rec)
    return _mc_iou(
        occupancies(gt, rays_per_point), occupancies(rec, rays_per_point), bounds, n_samples, as_rng(rng)
    )


def object_iou(
    gt_mesh: trimesh.Trimesh,
    recon_mesh: trimesh.Trimesh,
    *,
    n_samples: int = 200_000,
    rng: RngLike = 0,
    rays_per_point: int = 1,
    require_closed: bool = True,
) -> VolumeIoU:
    """Volume IoU of one GT object and one reconstructed object, sampled in their joint box.

    Same estimator as :func:`volume_iou` over a single pair; see there for arguments.
    """
    g = as_mesh(gt_mesh, "gt_mesh", require_closed=require_closed)
    r = as_mesh(recon_mesh, "recon_mesh", require_closed=require_closed)
    n_samples = count(n_samples, "n_samples")
    return _mc_iou(
        [MeshOccupancy(g, rays_per_point)],
        [MeshOccupancy(r, rays_per_point)],
        joint_bounds([g, r]),
        n_samples,
        as_rng(rng),
    )


def per_object_iou(
    gt_meshes: Sequence[trimesh.Trimesh],
    recon_meshes: Sequence[trimesh.Trimesh],
    pairs: Sequence[tuple[int, int]],
    *,
    n_samples: int = 200_000,
    rng: RngLike = 0,
    rays_per_point: int = 1,
    require_closed: bool = True,
) -> list[VolumeIoU]:
    """:func:`object_iou` for each ``(gt_index, recon_index)`` pair, in order.

    Each pair draws from its own child stream of ``rng`` so a pair's value does not depend on
    the others. Pairs usually come from :mod:`scenecomplete.evaluation.matching`.
    """
    gt = as_meshes(gt_meshes, "gt_meshes", require_closed=require_closed)
    rec = as_meshes(recon_meshes, "recon_meshes", allow_empty=True, require_closed=require_closed)
    pairs = check_pairs(pairs, len(gt), len(rec))
    n_samples = count(n_samples, "n_samples")
    rngs = as_rng(rng).spawn(len(pairs)) if pairs else []
    return [
        _mc_iou(
            [MeshOccupancy(gt[i], rays_per_point)],
            [MeshOccupancy(rec[j], rays_per_point)],
            joint_bounds([gt[i], rec[j]]),
            n_samples,
            r,
        )
        for (i, j), r in zip(pairs, rngs, strict=True)
    ]
