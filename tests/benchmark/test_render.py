"""Ray-cast rendering against analytic cases."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.benchmark.render import (
    NO_SURFACE,
    PALETTE,
    TABLE,
    SceneRaycaster,
    render_scene,
    table_texture,
)
from scenecomplete.model import CameraIntrinsics

CAMERA = CameraIntrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5, width=160, height=120)
IDENTITY = np.eye(4)


def box_at(depth_of_front_face: float, side: float = 0.1, x: float = 0.0) -> trimesh.Trimesh:
    box = trimesh.creation.box((side, side, side))
    box.apply_translation((x, 0.0, depth_of_front_face + side / 2.0))
    return box


def test_box_depth_equals_its_distance_and_mask_matches_projected_area():
    raycaster = SceneRaycaster([box_at(0.5)])
    view = render_scene(raycaster, IDENTITY, CAMERA, [PALETTE["red"]])
    mask = view.visible_masks[0]
    assert np.allclose(view.depth[mask], 0.5, atol=1e-5)
    side_px = 0.1 * CAMERA.fx / 0.5  # 60 px
    assert mask.sum() == pytest.approx(side_px**2, rel=0.04)
    assert np.allclose(view.normals[mask], [0.0, 0.0, -1.0], atol=1e-5)
    assert (view.instance[~mask] == NO_SURFACE).all()
    assert (view.depth[~mask] == 0).all()
    assert view.visible_fractions[0] == pytest.approx(1.0)


def test_depth_is_along_the_optical_axis_not_the_ray():
    wall = trimesh.creation.box((4.0, 4.0, 0.01))
    wall.apply_translation((0.0, 0.0, 1.005))
    view = render_scene(SceneRaycaster([wall]), IDENTITY, CAMERA, [PALETTE["white"]])
    assert np.allclose(view.depth, 1.0, atol=1e-5)  # corners too, although their rays are longer


def test_occlusion_visible_within_amodal_and_amodal_unaffected():
    back = box_at(0.6)
    front = box_at(0.4, side=0.04, x=0.0)
    alone = render_scene(SceneRaycaster([back]), IDENTITY, CAMERA, [PALETTE["red"]])
    both = render_scene(SceneRaycaster([back, front]), IDENTITY, CAMERA, [PALETTE["red"], PALETTE["blue"]])
    assert np.array_equal(both.amodal_masks[0], alone.visible_masks[0])
    assert not np.any(both.visible_masks[0] & ~both.amodal_masks[0])
    assert not np.any(both.visible_masks[0] & both.visible_masks[1])
    hidden = both.amodal_masks[0] & ~both.visible_masks[0]
    assert hidden.sum() == pytest.approx(both.visible_masks[1].sum(), rel=0.05)
    expected_fraction = 1.0 - both.visible_masks[1].sum() / alone.visible_masks[0].sum()
    assert both.visible_fractions[0] == pytest.approx(expected_fraction, abs=1e-9)
    assert both.visible_fractions[1] == pytest.approx(1.0)
    assert np.allclose(both.depth[both.visible_masks[1]], 0.4, atol=1e-5)


def test_camera_pose_moves_the_view():
    # The box sits 1 m along world +x; a camera there looking along +x (OpenCV: z forward)
    # must see it at the same depth as an identity camera sees the box at z = 0.5.
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.apply_translation((1.55, 0.0, 0.0))
    camera_to_world = np.eye(4)
    camera_to_world[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: x, y, z
    camera_to_world[:3, 3] = (1.0, 0.0, 0.0)
    view = render_scene(SceneRaycaster([box]), camera_to_world, CAMERA, [PALETTE["red"]])
    reference = render_scene(SceneRaycaster([box_at(0.5)]), IDENTITY, CAMERA, [PALETTE["red"]])
    assert np.array_equal(view.visible_masks, reference.visible_masks)
    assert np.allclose(view.depth, reference.depth, atol=1e-5)
    assert np.allclose(view.normals[view.visible_masks[0]], [0.0, 0.0, -1.0], atol=1e-5)


def test_table_instance_colours_and_shading():
    table = trimesh.creation.box((3.0, 3.0, 0.02))
    table.apply_translation((0.0, 0.0, 0.81))
    raycaster = SceneRaycaster([box_at(0.5)], table_mesh_world=table)
    view = render_scene(raycaster, IDENTITY, CAMERA, [PALETTE["red"]])
    assert (view.instance[~view.visible_masks[0]] == TABLE).all()
    red = view.rgb[view.visible_masks[0]].astype(int)
    assert (red[:, 0] > red[:, 1] + 50).all() and (red[:, 0] > red[:, 2] + 50).all()
    grey = view.rgb[view.instance == TABLE].astype(int)
    assert np.abs(grey[:, 0] - grey[:, 2]).max() < 25, "the table is grey"
    assert grey.std() > 2, "and textured"
    assert view.rgb.dtype == np.uint8 and view.rgb.shape == (120, 160, 3)


def test_smooth_normals_on_a_sphere_point_away_from_its_centre():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    sphere.apply_translation((0.0, 0.0, 0.6))
    view = render_scene(SceneRaycaster([sphere]), IDENTITY, CAMERA, [PALETTE["green"]])
    v, u = np.nonzero(view.visible_masks[0])
    z = view.depth[v, u].astype(np.float64)
    points = np.stack([(u - CAMERA.cx) * z / CAMERA.fx, (v - CAMERA.cy) * z / CAMERA.fy, z], axis=1)
    radial = points - np.array([0.0, 0.0, 0.6])
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    cosine = np.sum(radial * view.normals[v, u], axis=1)
    assert np.median(cosine) > 0.999


def test_table_texture_is_deterministic_and_bounded():
    points = np.random.default_rng(0).uniform(-1, 1, size=(1000, 3))
    a, b = table_texture(points, seed=3), table_texture(points, seed=3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, table_texture(points, seed=4))
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_colour_count_must_match():
    with pytest.raises(ValueError, match="colours for"):
        render_scene(SceneRaycaster([box_at(0.5)]), IDENTITY, CAMERA, [])
