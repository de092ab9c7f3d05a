"""render_mesh / render_meshes / MeshRaycaster against analytic cases (planes and boxes)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.geometry.render import MeshRaycaster, render_mesh, render_meshes
from scenecomplete.model import CameraIntrinsics

CAMERA = CameraIntrinsics(fx=500.0, fy=500.0, cx=159.5, cy=119.5, width=320, height=240)


def translation(x: float, y: float, z: float) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, 3] = [x, y, z]
    return transform


def test_plane_facing_camera_has_its_distance_as_depth_everywhere() -> None:
    wall = trimesh.creation.box((10.0, 10.0, 0.01))  # front face at z = -0.005 in its frame
    result = render_mesh(wall, CAMERA, translation(0.0, 0.0, 1.005))
    assert result.mask.all()
    np.testing.assert_allclose(result.depth, 1.0, atol=1e-5)
    np.testing.assert_allclose(result.normals.reshape(-1, 3), [[0.0, 0.0, -1.0]] * result.mask.size, atol=1e-6)
    assert (result.instance == 0).all()


def test_tilted_plane_depth_follows_the_plane_equation() -> None:
    # Plane through (0, 0, 1) tilted 30 degrees about the x axis: z = 1 + y tan(30).
    tilt = trimesh.transformations.rotation_matrix(np.radians(30.0), [1.0, 0.0, 0.0])
    plane = trimesh.creation.box((10.0, 10.0, 1e-4))
    result = render_mesh(plane, CAMERA, translation(0.0, 0.0, 1.0) @ tilt)
    v = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width][0]
    ray_y = (v - CAMERA.cy) / CAMERA.fy
    expected = 1.0 / (1.0 - ray_y * np.tan(np.radians(30.0)))  # z = 1 + (z ray_y) tan(30)
    np.testing.assert_allclose(result.depth, expected, atol=2e-4)
    # Turned to face the camera, and the Lambert term is the cosine to the ray.
    assert (result.normals[..., 2] < 0).all()
    centre = result.shading[int(CAMERA.cy), int(CAMERA.cx)]
    assert centre == pytest.approx(np.cos(np.radians(30.0)), abs=1e-3)


def test_box_footprint_matches_its_projection() -> None:
    box = trimesh.creation.box((0.2, 0.1, 0.1))  # front face 0.2 x 0.1 at z = 0.95
    result = render_mesh(box, CAMERA, translation(0.0, 0.0, 1.0))
    expected_width = 0.2 * CAMERA.fx / 0.95
    expected_height = 0.1 * CAMERA.fy / 0.95
    assert result.mask.sum() == pytest.approx(expected_width * expected_height, rel=0.03)
    assert result.depth[result.mask].min() == pytest.approx(0.95, abs=1e-5)
    assert (result.depth[~result.mask] == 0).all()
    assert (result.triangle_ids[~result.mask] == -1).all()
    assert (result.triangle_ids[result.mask] >= 0).all()
    assert result.rgb[0, 0].tolist() == [255, 255, 255]  # background


def test_shapes_and_dtypes() -> None:
    result = render_mesh(trimesh.creation.icosphere(radius=0.1), CAMERA, translation(0.0, 0.0, 0.5))
    assert result.depth.shape == (240, 320) and result.depth.dtype == np.float32
    assert result.normals.shape == (240, 320, 3)
    assert result.mask.dtype == bool
    assert result.triangle_ids.dtype == np.int64
    assert result.instance.dtype == np.int32
    assert result.rgb.shape == (240, 320, 3) and result.rgb.dtype == np.uint8
    assert result.has_colour == (False,)


def test_vertex_colours_are_interpolated() -> None:
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([10, 200, 30, 255], (len(box.vertices), 1)))
    result = render_mesh(box, CAMERA, translation(0.0, 0.0, 1.0), ambient=1.0)
    assert result.has_colour == (True,)
    assert result.rgb[int(CAMERA.cy), int(CAMERA.cx)].tolist() == [10, 200, 30]


def test_nearer_mesh_wins_and_instances_are_reported() -> None:
    far = trimesh.creation.box((10.0, 10.0, 0.01))
    near = trimesh.creation.box((0.1, 0.1, 0.1))
    result = render_meshes([far, near], CAMERA, [translation(0.0, 0.0, 2.0), translation(0.0, 0.0, 1.0)])
    centre = int(CAMERA.cy), int(CAMERA.cx)
    assert result.instance[centre] == 1
    assert result.depth[centre] == pytest.approx(0.95, abs=1e-5)
    assert result.instance[0, 0] == 0
    assert result.depth[0, 0] == pytest.approx(1.995, abs=1e-4)


def test_meshes_already_in_the_camera_frame() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.apply_translation([0.0, 0.0, 1.0])
    assert render_meshes([box], CAMERA).depth[int(CAMERA.cy), int(CAMERA.cx)] == pytest.approx(0.95, abs=1e-5)


def test_mesh_behind_the_camera_is_not_seen() -> None:
    result = render_mesh(trimesh.creation.box((0.1, 0.1, 0.1)), CAMERA, translation(0.0, 0.0, -1.0))
    assert not result.mask.any()


def test_mesh_straddling_the_camera_plane_is_cast_over_the_whole_image() -> None:
    floor = trimesh.creation.box((10.0, 0.01, 10.0))  # a floor below the camera reaching behind it
    result = render_mesh(floor, CAMERA, translation(0.0, 0.5, 0.0))
    assert result.mask[-1].all() and not result.mask[0].any()


def test_raycaster_matches_render_mesh_under_a_rotated_pose() -> None:
    mesh = trimesh.creation.box((0.1, 0.06, 0.04))
    pose = translation(0.02, -0.01, 0.6) @ trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])
    direct = render_mesh(mesh, CAMERA, pose)
    cached = MeshRaycaster(mesh).render(CAMERA, pose)
    assert (direct.mask == cached.mask).all()
    np.testing.assert_allclose(direct.depth, cached.depth, atol=1e-6)
    same_triangle = direct.triangle_ids == cached.triangle_ids
    np.testing.assert_allclose(direct.normals[same_triangle], cached.normals[same_triangle], atol=1e-5)


def test_raycaster_queries() -> None:
    caster = MeshRaycaster(trimesh.creation.box((1.0, 1.0, 1.0)))
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9], [2.0, 0.0, 0.0]])
    assert caster.occupancy(points).tolist() == [True, False, False]
    np.testing.assert_allclose(caster.distance(points), [0.5, 0.4, 1.5], atol=1e-6)
    closest, normals = caster.closest_points(points[1:2])
    np.testing.assert_allclose(closest, [[0.0, 0.0, 0.5]], atol=1e-6)
    np.testing.assert_allclose(normals, [[0.0, 0.0, 1.0]], atol=1e-6)


def test_bad_transform_is_rejected() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="4x4"):
        render_mesh(box, CAMERA, np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        render_mesh(box, CAMERA, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="transforms"):
        render_meshes([box, box], CAMERA, [np.eye(4)])
