"""The RealSense-like depth noise model against its own formulas."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from scenecomplete.benchmark.noise import (
    NOISELESS,
    DepthNoiseParams,
    apply_depth_noise,
    depth_edge_mask,
    disparity_depth_step,
    incidence_angles,
    stereo_shadow_mask,
)
from scenecomplete.model import CameraIntrinsics

CAMERA = CameraIntrinsics(fx=615.0, fy=615.0, cx=159.5, cy=119.5, width=320, height=240)
FRONTAL = np.broadcast_to(np.array([0.0, 0.0, -1.0], dtype=np.float32), (240, 320, 3))

# Only the axial noise: no dropouts, no quantisation, uncorrelated.
AXIAL_ONLY = replace(NOISELESS, axial_sigma_floor_m=0.001, axial_sigma_quadratic_m=0.0019, noise_correlation_px=0.0)


def plane(depth_m: float) -> np.ndarray:
    return np.full((240, 320), depth_m, dtype=np.float32)


def test_noiseless_parameters_return_the_input():
    depth = plane(0.7)
    depth[:10] = 0.0
    out = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(0), NOISELESS)
    assert np.array_equal(out, depth)


@pytest.mark.parametrize("distance", [0.4, 0.7, 1.2])
def test_axial_noise_follows_the_formula(distance):
    out = apply_depth_noise(plane(distance), FRONTAL, CAMERA, np.random.default_rng(1), AXIAL_ONLY)
    expected = 0.001 + 0.0019 * (distance - 0.4) ** 2
    assert float(np.std(out - distance)) == pytest.approx(expected, rel=0.03)
    assert abs(float(np.mean(out - distance))) < expected * 0.02


def test_noise_grows_with_distance_under_the_default_model():
    stds = []
    for distance in (0.4, 0.8, 1.5):
        out = apply_depth_noise(plane(distance), FRONTAL, CAMERA, np.random.default_rng(2), DepthNoiseParams())
        valid = out > 0
        stds.append(float(np.std(out[valid] - distance)))
    assert stds[0] < stds[1] < stds[2]


def test_grazing_angle_adds_noise():
    params = replace(AXIAL_ONLY, axial_angle_term_m=0.0001)
    sigma_frontal = params.axial_sigma(0.6, 0.0)
    sigma_60 = params.axial_sigma(0.6, np.radians(60.0))
    assert sigma_60 > sigma_frontal + 0.0003


def test_output_is_on_the_depth_unit_and_disparity_grids():
    params = replace(DepthNoiseParams(), depth_unit_m=0.0)
    out = apply_depth_noise(plane(0.8), FRONTAL, CAMERA, np.random.default_rng(3), params)
    valid = out > 0
    disparity_steps = CAMERA.fx * params.baseline_m / out[valid].astype(np.float64) / params.disparity_step_px
    assert np.allclose(disparity_steps, np.rint(disparity_steps), atol=1e-3)

    params = replace(DepthNoiseParams(), disparity_step_px=0.0)
    out = apply_depth_noise(plane(0.8), FRONTAL, CAMERA, np.random.default_rng(3), params)
    millimetres = out[out > 0].astype(np.float64) * 1000.0
    assert np.allclose(millimetres, np.rint(millimetres), atol=1e-3)


def test_disparity_step_grows_with_the_square_of_depth():
    params = DepthNoiseParams()
    near, far = disparity_depth_step(np.array([0.5, 1.0]), 615.0, params)
    assert far / near == pytest.approx(4.0)
    assert near == pytest.approx(0.25 / 32 / (615.0 * 0.05))
    # Without noise, a depth snaps to within half a step of the grid.
    quantised_only = replace(NOISELESS, disparity_step_px=params.disparity_step_px)
    out = apply_depth_noise(plane(1.0), FRONTAL, CAMERA, np.random.default_rng(0), quantised_only)
    assert abs(float(out[0, 0]) - 1.0) <= far / 2 + 1e-6


def box_in_front_of_wall(foreground=0.5, background=0.8):
    depth = plane(background)
    depth[80:160, 120:200] = foreground
    return depth


def test_stereo_shadow_is_left_of_the_object_and_as_wide_as_the_disparity_jump():
    depth = box_in_front_of_wall()
    shadow = stereo_shadow_mask(depth, CAMERA.fx, 0.05)
    expected_width = CAMERA.fx * 0.05 * (1 / 0.5 - 1 / 0.8)  # 23 px
    row = shadow[120]
    columns = np.nonzero(row)[0]
    assert columns.max() == 119, "the band ends at the object's left edge"
    assert len(columns) == pytest.approx(expected_width, abs=1.5)
    assert not shadow[:, 200:].any(), "nothing is hidden right of the object"
    assert not shadow[:80].any() and not shadow[160:].any()


def test_edge_dropout_happens_at_depth_discontinuities():
    depth = box_in_front_of_wall()
    edges = depth_edge_mask(depth, 0.01)
    assert edges[120, 119] and edges[120, 120] and edges[120, 199] and edges[120, 200]
    assert not edges[120, 160] and not edges[40, 40]
    params = replace(NOISELESS, edge_dropout_prob=0.5)
    out = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(4), params)
    dropped = out == 0
    assert 0.35 < dropped[edges].mean() < 0.65
    assert not dropped[~edges].any()


def test_default_model_drops_more_near_edges_than_inside_surfaces():
    depth = box_in_front_of_wall()
    out = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(5), DepthNoiseParams())
    dropped = out == 0
    edges = depth_edge_mask(depth, 0.01)
    assert dropped[edges].mean() > 10 * dropped[~edges].mean()


def test_grazing_surfaces_return_nothing():
    tilted = np.zeros((240, 320, 3), dtype=np.float32)
    angle = np.radians(82.0)
    tilted[..., 0] = np.sin(angle)
    tilted[..., 2] = -np.cos(angle)
    theta = incidence_angles(tilted, CAMERA)
    assert np.degrees(theta[120, 160]) == pytest.approx(82.0, abs=0.5)
    params = replace(NOISELESS, grazing_start_deg=70.0, grazing_full_deg=85.0)
    out = apply_depth_noise(plane(0.6), tilted, CAMERA, np.random.default_rng(6), params)
    centre = out[100:140, 140:180]
    assert 0.7 < (centre == 0).mean() < 0.9  # (82 - 70) / 15 = 0.8 of the returns are lost
    assert (apply_depth_noise(plane(0.6), FRONTAL, CAMERA, np.random.default_rng(6), params) > 0).all()


def test_random_and_blob_holes_have_the_requested_frequency():
    params = replace(NOISELESS, random_dropout_prob=0.01, blob_dropout_fraction=0.02)
    out = apply_depth_noise(plane(0.6), FRONTAL, CAMERA, np.random.default_rng(7), params)
    assert (out == 0).mean() == pytest.approx(0.01 + 0.02, abs=0.006)


def test_range_limits():
    params = replace(NOISELESS, min_depth_m=0.2, max_depth_m=1.0)
    depth = plane(0.5)
    depth[:, :10] = 0.1
    depth[:, -10:] = 1.5
    out = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(0), params)
    assert (out[:, :10] == 0).all() and (out[:, -10:] == 0).all() and (out[:, 10:-10] == 0.5).all()


def test_deterministic_from_the_generator_seed():
    depth = box_in_front_of_wall()
    a = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(11), DepthNoiseParams())
    b = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(11), DepthNoiseParams())
    c = apply_depth_noise(depth, FRONTAL, CAMERA, np.random.default_rng(12), DepthNoiseParams())
    assert a.dtype == np.float32 and a.shape == depth.shape
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_correlated_noise_keeps_its_standard_deviation():
    params = replace(AXIAL_ONLY, noise_correlation_px=1.5)
    out = apply_depth_noise(plane(0.9), FRONTAL, CAMERA, np.random.default_rng(8), params)
    residual = out.astype(np.float64) - 0.9
    assert float(np.std(residual)) == pytest.approx(params.axial_sigma(0.9), rel=0.1)
    # Neighbours are correlated: their difference has less variance than two independent draws.
    assert np.var(np.diff(residual, axis=1)) < 1.0 * np.var(residual)


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="does not match camera"):
        apply_depth_noise(np.ones((10, 10), np.float32), np.zeros((10, 10, 3)), CAMERA, np.random.default_rng(0))
