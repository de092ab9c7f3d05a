"""Surface metrics: area-weighted surface sampling, Chamfer distance, EMD and MMD-EMD.

Definitions (metres throughout):

* **Chamfer distance** between point sets ``A`` and ``B``::

      CD(A, B) = mean_a min_b |a - b|²  +  mean_b min_a |a - b|²        (m²)

  the two directional means of *squared* nearest-neighbour distances, summed (the paper reports
  ``CD x 1e4``). Computed with a k-d tree, exact.
* **EMD** between equal-size sets: the mean Euclidean (not squared) distance of the optimal
  one-to-one assignment, solved exactly by ``scipy.optimize.linear_sum_assignment`` (m; the paper
  reports ``x 1e2``). It costs ~0.2 s at 1024 points and ~0.8-1.3 s at 2048 points per pair on
  this project's CPU (cubic in the size), so per-object EMD defaults to 1024 points.
* **MMD-EMD** (Achlioptas et al., 2018, "Learning Representations and Generative Models for 3D
  Point Clouds", minimum matching distance): for each *reference* (ground-truth) shape, the
  smallest EMD to any shape of the other (reconstructed) set, averaged over the reference
  shapes. No pairing is imposed: two GT objects may have the same nearest reconstruction.
  :func:`mmd_emd` evaluates it exactly but skips pairs whose EMD provably cannot be the minimum
  (``EMD(A, B) >= |mean(A) - mean(B)|`` by the triangle inequality), which in a cluttered scene
  leaves about one assignment problem per GT object.

How the scene metrics use them (see :func:`scenecomplete.evaluation.scene_metrics`):

* ``cd`` and ``emd`` (scene level): the GT scene and the reconstructed scene are each treated as
  one surface, the concatenation of their objects' surfaces (no boolean union: where
  reconstructed objects interpenetrate, the buried parts of their surfaces are sampled too),
  sampled with the same number of points per side, area-weighted across objects.
* ``mmd_emd``: per object, each GT object against every reconstructed object (MMD above).
* ``per_object[k].emd`` / ``emd_matched``: EMD between the objects of each matched pair from
  :mod:`scenecomplete.evaluation.matching` (mask overlap or 3D centroid pairing), averaged over
  pairs; unmatched objects are counted, not scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from scenecomplete.errors import InputError
from scenecomplete.evaluation._checks import RngLike, as_meshes, as_points, as_rng, check_pairs, count


@dataclass(frozen=True)
class SurfaceSamples:
    """Points drawn on the surface of a list of meshes.

    Attributes:
        points: ``(N, 3)`` metres.
        normals: ``(N, 3)`` unit outward face normals at the points.
        mesh_index: ``(N,)`` which mesh of the list each point is on.
        face_index: ``(N,)`` the face of that mesh.
    """

    points: np.ndarray
    normals: np.ndarray
    mesh_index: np.ndarray
    face_index: np.ndarray


def sample_surface(meshes: Sequence[trimesh.Trimesh], n: int, rng: RngLike = 0) -> SurfaceSamples:
    """``n`` points uniform by area over the surfaces of all ``meshes`` together.

    Faces are drawn with probability proportional to their area (across meshes), then a point
    uniform in the triangle (``p = (1 - √r1) a + √r1 (1 - r2) b + √r1 r2 c``).

    Args:
        meshes: one or more triangle meshes, metres.
        n: number of points.
        rng: seed or generator.
    """
    ms = as_meshes(meshes, "meshes")
    n = count(n, "n")
    gen = as_rng(rng)
    areas = np.concatenate([m.area_faces for m in ms])
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise InputError("meshes", "total surface area is zero")
    offsets = np.cumsum([0] + [len(m.faces) for m in ms])
    cdf = np.cumsum(areas) / total
    flat = np.minimum(np.searchsorted(cdf, gen.random(n), side="right"), len(areas) - 1)
    mesh_index = np.searchsorted(offsets, flat, side="right") - 1
    face_index = flat - offsets[mesh_index]
    tri = np.concatenate([m.triangles for m in ms])[flat]
    nrm = np.concatenate([m.face_normals for m in ms])[flat]
    r1 = np.sqrt(gen.random(n))[:, None]
    r2 = gen.random(n)[:, None]
    pts = (1 - r1) * tri[:, 0] + r1 * (1 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]
    return SurfaceSamples(points=pts, normals=nrm, mesh_index=mesh_index, face_index=face_index)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance of two point sets, m²: ``mean_a min_b |a-b|² + mean_b min_a |a-b|²``.

    Args:
        a: ``(N, 3)`` metres.
        b: ``(M, 3)`` metres (sizes may differ).
    """
    a = as_points(a, "a")
    b = as_points(b, "b")
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float(np.mean(d_ab**2) + np.mean(d_ba**2))


def emd(a: np.ndarray, b: np.ndarray) -> float:
    """Earth mover's distance of two equal-size point sets, metres.

    The mean Euclidean distance under the optimal bijection (exact, Hungarian-type solver):
    ``min_σ (1/N) Σ_i |a_i - b_σ(i)|``.

    Args:
        a: ``(N, 3)`` metres.
        b: ``(N, 3)`` metres, the same ``N``.
    """
    a = as_points(a, "a")
    b = as_points(b, "b")
    if len(a) != len(b):
        raise InputError("b", f"EMD needs equal-size sets, got {len(a)} and {len(b)} points")
    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def mesh_chamfer(
    meshes_a: Sequence[trimesh.Trimesh],
    meshes_b: Sequence[trimesh.Trimesh],
    *,
    n_points: int = 2048,
    rng: RngLike = 0,
) -> float:
    """Chamfer distance (m²) between two mesh sets, each sampled with ``n_points`` by area."""
    ra, rb = as_rng(rng).spawn(2)
    return chamfer_distance(
        sample_surface(meshes_a, n_points, ra).points, sample_surface(meshes_b, n_points, rb).points
    )


def mesh_emd(
    meshes_a: Sequence[trimesh.Trimesh],
    meshes_b: Sequence[trimesh.Trimesh],
    *,
    n_points: int = 2048,
    rng: RngLike = 0,
) -> float:
    """EMD (m) between two mesh sets, each sampled with ``n_points`` by area."""
    ra, rb = as_rng(rng).spawn(2)
    return emd(sample_surface(meshes_a, n_points, ra).points, sample_surface(meshes_b, n_points, rb).points)


def object_clouds(meshes: Sequence[trimesh.Trimesh], n_points: int, rng: RngLike = 0) -> list[np.ndarray]:
    """One ``(n_points, 3)`` surface sample per mesh, each from its own child stream of ``rng``."""
    ms = as_meshes(meshes, "meshes", allow_empty=True)
    rngs = as_rng(rng).spawn(len(ms)) if ms else []
    return [sample_surface([m], n_points, r).points for m, r in zip(ms, rngs, strict=True)]


@dataclass(frozen=True)
class MMDResult:
    """Minimum matching distance (Achlioptas et al. 2018) of a reference set to another set.

    Attributes:
        mmd: mean over reference (GT) shapes of their smallest EMD to the other set, metres;
            NaN when the other set is empty.
        per_reference: ``[k]`` smallest EMD of reference shape ``k``, metres.
        nearest: ``[k]`` index of the other-set shape achieving it (-1 when the set is empty).
        n_evaluated: how many EMD problems were actually solved (after exact pruning).
    """

    mmd: float
    per_reference: tuple[float, ...]
    nearest: tuple[int, ...]
    n_evaluated: int


def mmd_emd(
    reference: Sequence[np.ndarray],
    others: Sequence[np.ndarray],
    *,
    cache: dict[tuple[int, int], float] | None = None,
) -> MMDResult:
    """MMD-EMD: for each reference cloud the minimum EMD to any cloud of ``others``, averaged.

    Exact. Candidates are tried in order of centroid distance and a candidate is skipped when
    its lower bound ``|mean(ref) - mean(other)|`` is not below the best EMD found so far.

    Args:
        reference: ground-truth object clouds, each ``(N, 3)`` metres.
        others: reconstructed object clouds, each ``(N, 3)`` metres, the same ``N``.
        cache: optional ``{(ref_index, other_index): emd}`` of values already computed (e.g. the
            matched pairs); it is read and filled in.
    """
    refs = [as_points(r, f"reference[{i}]") for i, r in enumerate(reference)]
    oth = [as_points(o, f"others[{j}]") for j, o in enumerate(others)]
    if not refs:
        raise InputError("reference", "needs at least one reference cloud")
    cache = {} if cache is None else cache
    if not oth:
        return MMDResult(float("nan"), tuple(float("nan") for _ in refs), tuple(-1 for _ in refs), 0)
    c_oth = np.stack([o.mean(axis=0) for o in oth])
    per, nearest, evaluated = [], [], 0
    for i, r in enumerate(refs):
        bound = np.linalg.norm(c_oth - r.mean(axis=0), axis=1)
        best, best_j = np.inf, -1
        for j in np.argsort(bound, kind="stable"):
            j = int(j)
            if bound[j] >= best:
                break
            if (i, j) not in cache:
                cache[(i, j)] = emd(r, oth[j])
                evaluated += 1
            if cache[(i, j)] < best:
                best, best_j = cache[(i, j)], j
        per.append(float(best))
        nearest.append(best_j)
    return MMDResult(float(np.mean(per)), tuple(per), tuple(nearest), evaluated)


def matched_emd(
    reference: Sequence[np.ndarray],
    others: Sequence[np.ndarray],
    pairs: Sequence[tuple[int, int]],
    *,
    cache: dict[tuple[int, int], float] | None = None,
) -> list[float]:
    """EMD (m) of each ``(reference_index, other_index)`` pair, in order (fills ``cache``)."""
    pairs = check_pairs(pairs, len(reference), len(others))
    cache = {} if cache is None else cache
    out = []
    for i, j in pairs:
        if (i, j) not in cache:
            cache[(i, j)] = emd(reference[i], others[j])
        out.append(cache[(i, j)])
    return out


def matched_chamfer(
    reference: Sequence[np.ndarray], others: Sequence[np.ndarray], pairs: Sequence[tuple[int, int]]
) -> list[float]:
    """Chamfer distance (m²) of each ``(reference_index, other_index)`` pair, in order."""
    pairs = check_pairs(pairs, len(reference), len(others))
    return [chamfer_distance(reference[i], others[j]) for i, j in pairs]
