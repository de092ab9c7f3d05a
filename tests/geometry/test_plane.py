"""Planes: least squares, RANSAC, orientation (smoke, exception, cardinality, feature)."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.geometry.plane import (
    PlaneFit,
    fit_plane_lstsq,
    fit_plane_ransac,
    orient_plane,
    plane_angle_deg,
    plane_basis,
    signed_distance,
)


def plane_points(normal, offset, n, rng, *, noise=0.0, extent=0.5):
    """``n`` points on ``normal . x + offset = 0`` (unit normal), spread over ``extent`` metres."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    basis = np.linalg.svd(normal[None])[2][1:]  # two directions in the plane
    coords = rng.uniform(-extent, extent, size=(n, 2))
    points = coords @ basis - offset * normal
    return points + rng.normal(0.0, noise, size=(n, 1)) * normal


# ------------------------------------------------------------------------- least squares


def test_lstsq_recovers_exact_plane():
    rng = np.random.default_rng(0)
    truth = np.array([0.0, -0.6, -0.8, 0.7])
    plane = orient_plane(fit_plane_lstsq(plane_points(truth[:3], truth[3], 200, rng)))
    assert plane.shape == (4,)
    assert np.linalg.norm(plane[:3]) == pytest.approx(1.0)
    np.testing.assert_allclose(plane, truth, atol=1e-9)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros((5, 2)), r"\(N, 3\)"),
        (np.zeros((2, 3)), "at least 3"),
        (np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]), "collinear"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), "NaN"),
    ],
)
def test_lstsq_rejects_bad_input(points, match):
    with pytest.raises(ValueError, match=match):
        fit_plane_lstsq(points)


# ------------------------------------------------------------------------- orientation


def test_orient_plane_points_normal_to_viewpoint():
    plane = np.array([0.0, 0.0, 1.0, -1.0])  # z = 1, normal away from the origin
    oriented = orient_plane(plane)
    assert signed_distance(np.zeros(3), oriented)[0] > 0
    np.testing.assert_allclose(oriented, -plane)
    assert plane_angle_deg(oriented, plane) == pytest.approx(180.0)
    beyond = orient_plane(plane, viewpoint=np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(beyond, plane)


# ------------------------------------------------------------------------- RANSAC


def test_ransac_finds_plane_among_outliers():
    rng = np.random.default_rng(1)
    normal = np.array([0.1, -0.7, -0.7]) / np.linalg.norm([0.1, -0.7, -0.7])
    truth = np.concatenate([normal, [0.6]])  # the camera (origin) is on the normal's side
    inliers = plane_points(truth[:3], truth[3], 3000, rng, noise=0.002)
    outliers = rng.uniform(-0.5, 0.5, size=(4000, 3)) + [0, 0, 0.8]
    points = np.concatenate([inliers, outliers])
    fit = fit_plane_ransac(points, np.random.default_rng(2), threshold=0.006)
    assert isinstance(fit, PlaneFit)
    assert fit.inliers.shape == (len(points),)
    assert plane_angle_deg(fit.plane, truth) < 0.5
    assert abs(fit.plane[3] - truth[3]) < 0.002
    assert fit.inliers[:3000].mean() > 0.95
    assert fit.rmse < 0.004
    assert fit.plane @ [0, 0, 0, 1] > 0  # normal towards the camera at the origin


def test_ransac_is_deterministic_for_a_seed():
    rng = np.random.default_rng(3)
    points = np.concatenate([plane_points([0, -1, -1], 0.5, 1000, rng, noise=0.002), rng.uniform(-1, 1, (1000, 3))])
    first = fit_plane_ransac(points, np.random.default_rng(7))
    second = fit_plane_ransac(points, np.random.default_rng(7))
    np.testing.assert_array_equal(first.plane, second.plane)
    np.testing.assert_array_equal(first.inliers, second.inliers)


def test_below_penalty_prefers_the_support_plane():
    """A large box top (more points) above the table: plain RANSAC takes the box top, the
    penalty for points behind a plane takes the table."""
    rng = np.random.default_rng(4)
    up = np.array([0.0, -0.6, -0.8])  # camera-frame "up": towards the camera
    table = plane_points(up, 0.8, 4000, rng, noise=0.001, extent=0.5)
    box_top = plane_points(up, 0.8 - 0.15, 6000, rng, noise=0.001, extent=0.1)
    points = np.concatenate([table, box_top])
    plain = fit_plane_ransac(points, np.random.default_rng(5))
    penalised = fit_plane_ransac(points, np.random.default_rng(5), below_penalty=0.5)
    assert plain.plane[3] == pytest.approx(0.65, abs=0.003)
    assert penalised.plane[3] == pytest.approx(0.8, abs=0.003)
    assert plane_angle_deg(penalised.plane, np.concatenate([up, [0.8]])) < 0.5


@pytest.mark.parametrize(
    "kwargs, match",
    [({"threshold": 0.0}, "threshold"), ({"iterations": 0}, "iterations")],
)
def test_ransac_rejects_bad_parameters(kwargs, match):
    points = plane_points([0, 0, 1], -1, 50, np.random.default_rng(0))
    with pytest.raises(ValueError, match=match):
        fit_plane_ransac(points, np.random.default_rng(0), **kwargs)


def test_ransac_rejects_degenerate_points():
    with pytest.raises(ValueError):
        fit_plane_ransac(np.zeros((20, 3)), np.random.default_rng(0))


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, -0.7071, -0.7071)])
def test_plane_basis_is_orthonormal_and_in_the_plane(normal):
    normal = np.asarray(normal) / np.linalg.norm(normal)
    basis = plane_basis(normal)
    assert basis.shape == (3, 2)
    np.testing.assert_allclose(basis.T @ basis, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(normal @ basis, 0.0, atol=1e-12)
