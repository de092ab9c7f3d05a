"""Chamfer, EMD and MMD-EMD against brute force and analytic values."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist

from scenecomplete.errors import InputError
from scenecomplete.evaluation import (
    chamfer_distance,
    emd,
    matched_emd,
    mesh_chamfer,
    mesh_emd,
    mmd_emd,
    sample_surface,
)


def _brute_chamfer(a, b):
    d = cdist(a, b) ** 2
    return d.min(axis=1).mean() + d.min(axis=0).mean()


def _brute_emd(a, b):
    return min(np.mean(np.linalg.norm(a - b[list(p)], axis=1)) for p in itertools.permutations(range(len(a))))


def test_chamfer_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(70, 3)) + 0.3
    assert chamfer_distance(a, b) == pytest.approx(_brute_chamfer(a, b), rel=1e-12)
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a), rel=1e-12)
    assert chamfer_distance(a, a) == 0.0


def test_emd_against_brute_force_permutations():
    rng = np.random.default_rng(1)
    for _ in range(5):
        a, b = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
        assert emd(a, b) == pytest.approx(_brute_emd(a, b), rel=1e-12)


def test_emd_of_self_and_translate():
    a = np.random.default_rng(2).normal(size=(300, 3)) * 0.05
    assert emd(a, a) == 0.0
    t = np.array([0.01, -0.02, 0.005])
    assert emd(a, a + t) == pytest.approx(np.linalg.norm(t), rel=1e-9)


def test_emd_needs_equal_sizes():
    with pytest.raises(InputError, match="equal-size"):
        emd(np.zeros((3, 3)), np.zeros((4, 3)))


def test_sample_surface_is_on_surface_and_area_weighted():
    small = trimesh.creation.box((0.05, 0.05, 0.05))
    big = trimesh.creation.box((0.1, 0.1, 0.1))
    big.apply_translation((1.0, 0, 0))
    s = sample_surface([small, big], 20_000, rng=0)
    share_big = np.mean(s.mesh_index == 1)
    p = big.area / (big.area + small.area)
    assert abs(share_big - p) < 4 * np.sqrt(p * (1 - p) / 20_000)
    for k, m in enumerate((small, big)):
        local = s.points[s.mesh_index == k] - m.bounds.mean(axis=0)
        half = m.extents / 2
        # every point lies on some face: one coordinate at +-half, the others within
        assert np.all(np.isclose(np.abs(local), half, atol=1e-12).any(axis=1))
        assert np.all(np.abs(local) <= half + 1e-12)
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    again = sample_surface([small, big], 20_000, rng=0)
    assert np.array_equal(s.points, again.points)


def test_normals_point_outward():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    s = sample_surface([sphere], 1000, rng=3)
    assert np.all(np.einsum("ij,ij->i", s.normals, s.points) > 0)


def test_concentric_spheres_chamfer_and_emd():
    r1, r2 = 0.05, 0.07
    a = trimesh.creation.icosphere(subdivisions=5, radius=r1)
    b = trimesh.creation.icosphere(subdivisions=5, radius=r2)
    cd = mesh_chamfer([a], [b], n_points=2048, rng=0)
    assert cd == pytest.approx(2 * (r2 - r1) ** 2, rel=0.1)
    # EMD lies between the radial gap (its lower bound) and the gap plus the sampling noise.
    e = mesh_emd([a], [b], n_points=512, rng=0)
    assert r2 - r1 - 1e-4 < e < (r2 - r1) * 1.3


def test_mmd_emd_equals_exhaustive_minimum():
    rng = np.random.default_rng(4)
    ref = [rng.normal(size=(64, 3)) * 0.02 + rng.uniform(-0.1, 0.1, 3) for _ in range(4)]
    oth = [rng.normal(size=(64, 3)) * 0.02 + rng.uniform(-0.1, 0.1, 3) for _ in range(5)]
    full = np.array([[emd(r, o) for o in oth] for r in ref])
    res = mmd_emd(ref, oth)
    assert res.mmd == pytest.approx(full.min(axis=1).mean(), rel=1e-12)
    assert list(res.nearest) == list(full.argmin(axis=1))
    assert res.n_evaluated <= full.size


def test_mmd_uses_and_fills_cache_and_handles_empty():
    rng = np.random.default_rng(5)
    ref = [rng.normal(size=(32, 3)) for _ in range(2)]
    oth = [ref[1] + 0.001, ref[0] + 0.002]
    cache: dict = {}
    m = matched_emd(ref, oth, [(0, 1), (1, 0)], cache=cache)
    assert m == pytest.approx([0.002 * np.sqrt(3), 0.001 * np.sqrt(3)])
    res = mmd_emd(ref, oth, cache=cache)
    assert res.nearest == (1, 0)
    assert np.isnan(mmd_emd(ref, []).mmd)
    with pytest.raises(InputError, match="reference"):
        mmd_emd([], oth)


def test_rejects_bad_points():
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        chamfer_distance(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="NaN"):
        chamfer_distance(np.full((4, 3), np.nan), np.zeros((4, 3)))
