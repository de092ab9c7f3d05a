"""Rigid transforms as numpy arrays: ``(4, 4)`` homogeneous matrices, ``(3, 3)`` rotations.

Cameras follow the OpenCV convention (x right, y down, z forward); a pose named
``a_from_b`` (or ``b_to_a``) maps points of frame ``b`` into frame ``a``.
"""

from __future__ import annotations

import math

import numpy as np

WORLD_UP = np.array([0.0, 0.0, 1.0])
"""The up direction of the world frames this project builds (a table's normal): ``+z``."""


def rigid_inverse(transform: np.ndarray) -> np.ndarray:
    """``(4, 4)`` inverse of a rigid ``(4, 4)`` transform (rotation transposed, no general inverse)."""
    inverse = np.eye(4)
    inverse[:3, :3] = transform[:3, :3].T
    inverse[:3, 3] = -transform[:3, :3].T @ transform[:3, 3]
    return inverse


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points mapped by a ``(4, 4)`` transform."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``angle_rad`` about ``axis`` (any length; Rodrigues' formula)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * skew + (1.0 - math.cos(angle_rad)) * (skew @ skew)


def rotation_about_point(axis: np.ndarray, angle_rad: float, pivot: np.ndarray) -> np.ndarray:
    """``(4, 4)`` rotation by ``angle_rad`` about the line along ``axis`` through ``pivot``."""
    rotation = rotation_about(axis, angle_rad)
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = pivot - rotation @ pivot
    return transform


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in radians of the rotation taking ``(3, 3)`` rotation ``b`` to ``a``."""
    cosine = (np.trace(a @ b.T) - 1.0) / 2.0
    return math.acos(float(np.clip(cosine, -1.0, 1.0)))


def yaw(angle_rad: float) -> np.ndarray:
    """``(4, 4)`` rotation by ``angle_rad`` about the world's up axis through the origin."""
    transform = np.eye(4)
    transform[:3, :3] = rotation_about(WORLD_UP, angle_rad)
    return transform


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = WORLD_UP, roll_rad: float = 0.0
) -> np.ndarray:
    """``(4, 4)`` world-from-camera pose of an OpenCV camera at ``eye`` looking at ``target``.

    With no roll the image's ``y`` axis (down) points down along ``up``; ``roll_rad`` turns the
    camera about its optical axis. Looking along ``up`` leaves the image's rotation free: the
    image's ``x`` axis is then the world's ``x`` (its ``y`` if looking along ``x``).
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:  # looking along up: any axis across the view will do
        right = np.array([1.0, 0.0, 0.0]) if abs(forward[0]) < 0.5 else np.array([0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.column_stack([right, down, forward])
    if roll_rad:
        rotation = rotation @ rotation_about(np.array([0.0, 0.0, 1.0]), roll_rad)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = eye
    return pose
