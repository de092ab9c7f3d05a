"""Rigid transforms: look_at builds OpenCV cameras, inverses and rotations compose as they should."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scenecomplete.geometry.transforms import (
    look_at,
    rigid_inverse,
    rotation_about,
    rotation_about_point,
    rotation_angle,
    transform_points,
    yaw,
)


def test_look_at_puts_the_target_on_the_optical_axis_with_the_image_upright():
    eye, target = np.array([0.3, -0.5, 0.4]), np.array([0.0, 0.05, 0.02])
    pose = look_at(eye, target)
    assert pose.shape == (4, 4)
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(pose[:3, :3]), 1.0)
    in_camera = transform_points(rigid_inverse(pose), target[None, :])[0]
    assert np.allclose(in_camera[:2], 0.0) and in_camera[2] == pytest.approx(np.linalg.norm(target - eye))
    assert pose[2, 1] < 0  # the image's y (down) points down the world's z


def test_look_at_with_another_up_and_a_roll():
    front = look_at([0, 0, 3], [0, 0, 0], up=[0, 1, 0])
    assert np.allclose(front[:3, :3], np.diag([1, -1, -1])) and np.allclose(front[:3, 3], [0, 0, 3])
    rolled = look_at([0, 0, 3], [0, 0, 0], up=[0, 1, 0], roll_rad=math.pi / 2)
    assert np.allclose(rolled[:3, 2], front[:3, 2])  # the optical axis stays
    assert np.allclose(rolled[:3, 0], front[:3, 1])  # the image turned a quarter about it


def test_look_at_along_up_is_still_a_camera():
    pose = look_at([0.0, 0.0, 0.6], [0.0, 0.0, 0.0])
    assert np.allclose(pose[:3, :3], np.diag([1.0, -1.0, -1.0]))
    along_x = look_at([2.0, 0.0, 0.0], [0.0, 0.0, 0.0], up=[1.0, 0.0, 0.0])
    assert np.allclose(along_x[:3, :3] @ along_x[:3, :3].T, np.eye(3))


def test_rigid_inverse_undoes_the_transform():
    transform = look_at([0.2, 0.4, 0.5], [0.0, 0.0, 0.0])
    assert np.allclose(rigid_inverse(transform) @ transform, np.eye(4))
    points = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(transform_points(rigid_inverse(transform), transform_points(transform, points)), points)
    assert transform_points(transform, np.zeros((0, 3))).shape == (0, 3)


def test_rotations_about_axes_and_points():
    quarter = rotation_about([0.0, 0.0, 2.0], math.pi / 2)
    assert np.allclose(quarter @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    assert np.allclose(yaw(math.pi / 2)[:3, :3], quarter) and np.allclose(yaw(0.3)[:3, 3], 0.0)
    assert rotation_angle(quarter, np.eye(3)) == pytest.approx(math.pi / 2)
    pivot = np.array([1.0, 1.0, 0.0])
    about_pivot = rotation_about_point([0.0, 0.0, 1.0], math.pi, pivot)
    assert np.allclose(transform_points(about_pivot, pivot[None, :]), pivot)
    assert np.allclose(transform_points(about_pivot, np.array([[2.0, 1.0, 0.0]])), [[0.0, 1.0, 0.0]])
