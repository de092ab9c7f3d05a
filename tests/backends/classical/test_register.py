"""Classical registration: visible-side ICP from several starts, FPFH + RANSAC global starts."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.classical.register import (
    ClassicalRegisterConfig,
    ClassicalRegistrar,
    register_mesh,
)
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.render import render_mesh, render_meshes
from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame
from scenecomplete.stages.contracts import AmodalView, GenerationInput, SceneContext
from scenecomplete.stages.pose_scoring import PoseScoring, RegistrationError, score_pose
from scenecomplete.stages.registry import load_backend_config

CAMERA = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
# The camera looks down at the table at 45 degrees; the table's normal (up) in the camera frame.
UP = np.array([0.0, -np.sqrt(0.5), -np.sqrt(0.5)])
TABLE = np.array([*UP, 0.0])  # only the normal matters to registration


def rotation(axis, degrees: float, pivot=(0.0, 0.0, 0.0)) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(degrees), np.asarray(axis, float), pivot)


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def box_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) up to the box's symmetries (180 degrees about each axis), and
    translation error (metres)."""
    symmetries = [np.eye(4)] + [rotation(axis, 180.0) for axis in np.eye(3)]
    angle = min(rotation_error_deg(estimate, truth @ s) for s in symmetries)
    return angle, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def observe(mesh: trimesh.Trimesh, camera_from_mesh: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """What a depth camera sees of the mesh standing on a table, with 1.5 mm noise: the
    object's camera-frame points and the ``(H, W)`` depth image (table included)."""
    table = trimesh.creation.box((2.0, 2.0, 0.01))
    table_pose = standing(table, 0.0, [0.0, 0.0, 0.0])
    lowest = float(np.min((mesh.vertices @ camera_from_mesh[:3, :3].T + camera_from_mesh[:3, 3]) @ UP))
    table_pose[:3, 3] = UP * (lowest - 0.005 - 0.001)
    view = render_meshes([mesh, table], CAMERA, [camera_from_mesh, table_pose])
    depth = view.depth + np.random.default_rng(seed).normal(0.0, 0.0015, view.depth.shape)
    depth = np.where(view.mask, depth, 0.0)
    return backproject(depth, CAMERA, view.instance == 0), depth.astype(np.float32)


def partial_cloud(mesh: trimesh.Trimesh, camera_from_mesh: np.ndarray, seed: int = 0) -> np.ndarray:
    """The camera-frame points a depth camera sees of the mesh, with 1.5 mm noise."""
    return observe(mesh, camera_from_mesh, seed)[0]


def standing(mesh: trimesh.Trimesh, yaw_deg: float, position) -> np.ndarray:
    """Camera-from-mesh pose of a mesh standing on the table (its z up), turned by ``yaw``."""
    camera_from_table = np.eye(4)
    camera_from_table[:3, :3] = np.stack([[1.0, 0.0, 0.0], np.cross(UP, [1.0, 0.0, 0.0]), UP], axis=1)
    camera_from_table[:3, 3] = position
    return camera_from_table @ rotation([0, 0, 1], yaw_deg)


BOX = trimesh.creation.box((0.08, 0.05, 0.12))
CYLINDER = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=64)
# An L-shaped block with arms of 10 and 7 cm: no symmetry (equal arms would make it symmetric
# about the diagonal), so every turn or flip is a different pose.
L_BLOCK = trimesh.boolean.union(
    [
        trimesh.creation.box((0.10, 0.04, 0.06)),
        trimesh.creation.box((0.04, 0.03, 0.06)).apply_translation([0.03, 0.035, 0.0]),
    ],
    engine="manifold",
)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_perturbed_box(seed: int) -> None:
    truth = standing(BOX, 30.0 * seed + 10.0, [0.03, 0.02, 0.65])
    start = truth @ rotation([1.0, 0.5, 0.2], 20.0)
    start[:3, 3] += [0.015, -0.01, 0.015]
    result = register_mesh(partial_cloud(BOX, truth, seed), BOX, start, CAMERA, TABLE, ClassicalRegisterConfig())
    angle, offset = box_error(result.pose.as_matrix(), truth)
    assert angle < 3.0 and offset < 0.005
    assert result.fitness > 0.9 and result.rmse < 0.003


def test_recovers_a_perturbed_cylinder_up_to_its_axis() -> None:
    truth = standing(CYLINDER, 0.0, [-0.05, 0.0, 0.6]) @ rotation([1, 0, 0], 90.0)  # lying on its side
    start = truth @ rotation([0.0, 1.0, 0.3], 15.0)
    start[:3, 3] += [0.01, 0.01, -0.01]
    result = register_mesh(partial_cloud(CYLINDER, truth), CYLINDER, start, CAMERA, TABLE, ClassicalRegisterConfig())
    estimate = result.pose.as_matrix()
    axis_error = np.degrees(np.arccos(min(1.0, abs(estimate[:3, 2] @ truth[:3, 2]))))
    assert axis_error < 3.0
    assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.005


def test_recovers_a_large_turn_about_the_table_normal() -> None:
    truth = standing(L_BLOCK, 35.0, [0.0, 0.03, 0.6])
    centre = truth[:3, :3] @ L_BLOCK.centroid + truth[:3, 3]
    start = rotation(UP, 110.0, centre) @ truth
    result = register_mesh(partial_cloud(L_BLOCK, truth), L_BLOCK, start, CAMERA, TABLE, ClassicalRegisterConfig())
    estimate = result.pose.as_matrix()
    assert rotation_error_deg(estimate, truth) < 3.0
    assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.005


def test_wider_search_finds_a_pose_far_from_the_start() -> None:
    truth = standing(L_BLOCK, -20.0, [0.02, 0.0, 0.55])
    start = truth @ rotation([1.0, 1.0, 0.0], 90.0)  # not a turn about the table normal
    start[:3, 3] += [0.03, 0.0, 0.02]
    points, depth = observe(L_BLOCK, truth)
    # From this view a flipped block explains the points as well; only the depth image (the
    # flipped one would stand in space the camera saw empty) tells them apart.
    result = register_mesh(points, L_BLOCK, start, CAMERA, TABLE, ClassicalRegisterConfig(), depth=depth)
    estimate = result.pose.as_matrix()
    assert rotation_error_deg(estimate, truth) < 3.0
    assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.005


@pytest.mark.parametrize("mesh", [BOX, CYLINDER, L_BLOCK], ids=["box", "cylinder", "L"])
def test_mesh_already_in_the_camera_frame_stays_put(mesh: trimesh.Trimesh) -> None:
    # A classical generator builds the mesh in the camera frame: the initial pose is identity.
    in_camera = mesh.copy().apply_transform(standing(mesh, 25.0, [0.0, 0.02, 0.6]))
    result = register_mesh(
        partial_cloud(in_camera, np.eye(4)), in_camera, np.eye(4), CAMERA, TABLE, ClassicalRegisterConfig()
    )
    estimate = result.pose.as_matrix()
    assert rotation_error_deg(estimate, np.eye(4)) < 1.0
    # The mesh sits where it was (its origin is the camera, so compare where its centre went).
    centre = in_camera.centroid
    assert np.linalg.norm(estimate[:3, :3] @ centre + estimate[:3, 3] - centre) < 0.001


def test_never_worse_than_the_initial_pose() -> None:
    # A wrong mesh (a ball for a box): nothing fits well, but the answer must not be worse than
    # the pose it was given.
    truth = standing(BOX, 15.0, [0.0, 0.0, 0.6])
    points = partial_cloud(BOX, truth)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    config = ClassicalRegisterConfig()
    result = register_mesh(points, ball, truth, CAMERA, TABLE, config)
    initial_fitness, _ = score_pose(points, ball, truth, CAMERA, config.scoring())
    assert result.fitness >= initial_fitness


def test_back_of_the_mesh_does_not_explain_the_observation() -> None:
    # A slab seen face on. Moved 2 cm towards the camera, its far face lies exactly on the
    # observed points: a perfect fit by distance to the whole mesh, but the camera would see
    # the near face 2 cm in front of them.
    slab = trimesh.creation.box((0.12, 0.12, 0.02))
    truth = np.eye(4)
    truth[:3, 3] = [0.0, 0.0, 0.6]
    points = partial_cloud(slab, truth)
    config = ClassicalRegisterConfig()
    in_front, _ = score_pose(points, slab, truth, CAMERA, config.scoring())
    behind = truth.copy()
    behind[2, 3] -= 0.02
    on_back, _ = score_pose(points, slab, behind, CAMERA, config.scoring())
    assert in_front > 0.95 and on_back < 0.05


def test_thin_plate_with_sensor_noise_fits() -> None:
    # 4 mm thick with 1.5 mm depth noise: points fall behind the front face, nearer the back
    # face than the front; they are still explained by the front, the face the camera sees.
    plate = trimesh.creation.box((0.12, 0.12, 0.004))
    truth = np.eye(4)
    truth[:3, 3] = [0.0, 0.0, 0.6]
    fitness, rmse = score_pose(partial_cloud(plate, truth), plate, truth, CAMERA, ClassicalRegisterConfig().scoring())
    assert fitness > 0.95 and rmse < 0.002


def test_backend_reads_the_request() -> None:
    in_camera = BOX.copy().apply_transform(standing(BOX, 0.0, [0.0, 0.0, 0.6]))
    points = partial_cloud(in_camera, np.eye(4))
    frame = RGBDFrame(
        scene_id="register-test",
        rgb=np.zeros((480, 640, 3), np.uint8),
        depth=render_mesh(in_camera, CAMERA, np.eye(4)).depth,
        intrinsics=CAMERA,
    )
    mask = frame.valid_depth
    request = GenerationInput(
        object_index=0,
        context=SceneContext(frame=frame, table_plane=TABLE, masks=mask[None]),
        amodal=AmodalView(mask=mask, rgb=np.asarray(frame.rgb), crop=(0, 0, 640, 480)),
        points=points,
    )
    registrar = load_backend_config("register", "classical").build()
    assert isinstance(registrar, ClassicalRegistrar)
    result = registrar.register(request, in_camera, Pose.identity())
    assert rotation_error_deg(result.pose.as_matrix(), np.eye(4)) < 1.0


def test_deterministic() -> None:
    truth = standing(L_BLOCK, 10.0, [0.0, 0.0, 0.6])
    start = truth @ rotation([1.0, 1.0, 0.0], 90.0)
    points = partial_cloud(L_BLOCK, truth)
    first = register_mesh(points, L_BLOCK, start, CAMERA, TABLE, ClassicalRegisterConfig())
    second = register_mesh(points, L_BLOCK, start, CAMERA, TABLE, ClassicalRegisterConfig())
    np.testing.assert_allclose(first.pose.as_matrix(), second.pose.as_matrix(), atol=1e-9)


def test_too_few_points_is_an_error() -> None:
    with pytest.raises(RegistrationError, match="at least 10"):
        register_mesh(np.zeros((5, 3)), BOX, np.eye(4), CAMERA, TABLE, ClassicalRegisterConfig())


def test_collinear_points_are_an_error() -> None:
    line = np.stack([np.linspace(-0.05, 0.05, 50), np.zeros(50), np.full(50, 0.6)], axis=1)
    with pytest.raises(RegistrationError, match="degenerate"):
        register_mesh(line, BOX, np.eye(4), CAMERA, TABLE, ClassicalRegisterConfig())


def test_the_registrars_score_poses_alike():
    from scenecomplete.backends.foundation.foundationpose import FoundationPoseConfig

    assert ClassicalRegisterConfig().scoring() == PoseScoring() == FoundationPoseConfig().scoring()
    assert ClassicalRegisterConfig(inlier_distance=0.02).scoring().inlier_distance == 0.02
