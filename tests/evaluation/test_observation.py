"""Ground-truth-free metrics on an analytic frame: a box in front of a wall."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.errors import InputError
from scenecomplete.evaluation import free_space_mask, interpenetration, observation_metrics
from scenecomplete.model import CameraIntrinsics

K = CameraIntrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
Z_FRONT, Z_WALL, HALF = 0.5, 1.0, 0.05  # box front face z = 0.5, |x|, |y| <= 0.05; wall at z = 1


def _frame():
    """Analytic depth: rays through the box's front face see it, the rest see the wall."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    x = (u - K.cx) / K.fx * Z_FRONT
    y = (v - K.cy) / K.fy * Z_FRONT
    mask = (np.abs(x) <= HALF) & (np.abs(y) <= HALF)
    depth = np.where(mask, Z_FRONT, Z_WALL)
    return depth, mask


def _box(z0, z1, half=HALF, xy=(0.0, 0.0)):
    m = trimesh.creation.box((2 * half, 2 * half, z1 - z0))
    m.apply_translation((xy[0], xy[1], (z0 + z1) / 2))
    return m


def test_exact_box_explains_the_frame():
    depth, mask = _frame()
    res = observation_metrics(depth, K, [mask], [_box(Z_FRONT, 0.6)], n_samples=100_000, rng=0)
    assert res.n_observed_points == mask.sum()
    assert res.surface_fraction == 1.0 and res.surface_fraction_per_object == (1.0,)
    assert res.free_space_volume == 0.0 and res.free_space_fraction == 0.0
    assert res.recon_volume == pytest.approx(0.1 * 0.1 * 0.1, rel=0.02)
    assert res.interpenetration.total_pairwise == 0.0


def test_surface_fraction_against_offsets():
    depth, mask = _frame()
    near = observation_metrics(depth, K, [mask], [_box(Z_FRONT + 0.003, 0.6)], n_samples=1000, rng=0)
    far = observation_metrics(depth, K, [mask], [_box(Z_FRONT + 0.02, 0.6)], n_samples=1000, rng=0)
    assert near.surface_fraction == 1.0
    assert far.surface_fraction == 0.0


def test_free_space_violation_of_a_box_grown_towards_the_camera():
    depth, mask = _frame()
    z0, margin = 0.47, 0.01
    res = observation_metrics(
        depth, K, [mask], [_box(z0, 0.6)], free_space_margin=margin, n_samples=400_000, rng=1
    )
    # Inside the box, exactly the slab z < Z_FRONT - margin is in front of what the camera saw.
    truth = (2 * HALF) ** 2 * (Z_FRONT - margin - z0)
    assert abs(res.free_space_volume - truth) <= 4 * res.free_space_volume_stderr
    assert res.free_space_fraction == pytest.approx(truth / (0.1 * 0.1 * 0.13), rel=0.05)
    assert res.free_space_per_object[0] == pytest.approx(res.free_space_volume)


def test_free_space_mask_rules():
    depth, _ = _frame()
    depth[0, 0] = 0.0  # a hole
    pts = np.array(
        [
            [0.0, 0.0, 0.45],  # in front of the box face: free space
            [0.0, 0.0, 0.495],  # within the margin: not counted
            [0.0, 0.0, 0.55],  # behind the observed surface: occluded
            [0.3, 0.0, 0.8],  # left of the box, in front of the wall: free space
            [0.0, 0.0, -0.1],  # behind the camera
            [5.0, 0.0, 0.5],  # outside the image
            [(0 - K.cx) / K.fx * 0.3, (0 - K.cy) / K.fy * 0.3, 0.3],  # next to the hole
        ]
    )
    assert free_space_mask(pts, depth, K, 0.01).tolist() == [True, False, False, True, False, False, False]


def test_interpenetration_volumes():
    a = _box(0.5, 0.6)
    b = _box(0.5, 0.6, xy=(0.07, 0.0))  # overlaps a by 0.03 x 0.1 x 0.1
    # table: OpenCV y points down, "up" is -y; the plane y = 0.03 cuts 0.02 off each box's bottom
    table = np.array([0.0, -1.0, 0.0, 0.03])
    res = interpenetration([a, b], table, n_samples=400_000, rng=2)
    pair_truth = 0.03 * 0.1 * 0.1
    assert abs(res.pairwise[0, 1] - pair_truth) <= 4 * res.stderr_pairwise[0, 1]
    assert res.pairwise[0, 1] == res.pairwise[1, 0]
    assert res.total_pairwise == res.pairwise[0, 1]
    assert res.below_table == pytest.approx([0.02 * 0.1 * 0.1] * 2, rel=0.05)
    assert res.pairwise[0, 0] == pytest.approx(a.volume, rel=0.02)
    none = interpenetration([a], None, n_samples=1000, rng=0)
    assert none.total_below_table == 0.0


def test_per_object_surface_fraction_uses_its_own_mesh():
    depth, mask = _frame()
    left = mask & (np.arange(K.width)[None, :] < K.cx)
    right = mask & ~left
    good = _box(Z_FRONT, 0.6)
    wrong = _box(Z_FRONT + 0.05, 0.6)
    res = observation_metrics(depth, K, [left, right], [good, wrong], n_samples=1000, rng=0)
    assert res.surface_fraction_per_object == (1.0, 0.0)
    assert res.surface_fraction == 1.0  # scene level: every point is near some surface


def test_rejects_bad_inputs():
    depth, mask = _frame()
    with pytest.raises(InputError, match="depth"):
        observation_metrics(depth[:10], K, [mask], [_box(0.5, 0.6)])
    with pytest.raises(InputError, match="2 masks for 1 meshes"):
        observation_metrics(depth, K, [mask, mask], [_box(0.5, 0.6)])
    with pytest.raises(InputError, match="no valid"):
        observation_metrics(np.zeros_like(depth), K, [mask], [_box(0.5, 0.6)])


def test_depth_disagreement_is_the_clipped_depth_error_over_the_mask():
    depth, mask = _frame()
    exact = observation_metrics(depth, K, [mask], [_box(Z_FRONT, 0.6)], n_samples=1000, rng=0)
    assert exact.depth_disagreement == pytest.approx(0.0, abs=1e-4)
    behind = observation_metrics(depth, K, [mask], [_box(Z_FRONT + 0.01, 0.6)], n_samples=1000, rng=0)
    assert behind.depth_disagreement == pytest.approx(0.01, abs=5e-4)
    assert behind.depth_disagreement_per_object == pytest.approx((behind.depth_disagreement,))
    # A mesh that covers none of the mask: every pixel is a miss, counted at the truncation.
    aside = observation_metrics(depth, K, [mask], [_box(Z_FRONT, 0.6, half=0.02, xy=(0.3, 0.3))], n_samples=1000,
                                depth_truncation=0.02, rng=0)
    assert aside.depth_disagreement == pytest.approx(0.02)
    assert "depth_disagreement" in behind.as_dict()
