"""The shape-completion building blocks: support frame, free space, voxels, families."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.classical.generate import ClassicalGenerateConfig
from scenecomplete.backends.classical.shapes.freespace import free_space_from_depth
from scenecomplete.backends.classical.shapes.shell import (
    cavity_fraction,
    is_thin_walled,
    see_through_fraction,
    seen_into_fraction,
)
from scenecomplete.backends.classical.shapes.slices import hull_footprint
from scenecomplete.backends.classical.shapes.superquadric import fit_best_superquadrics
from scenecomplete.backends.classical.shapes.support import support_frame
from scenecomplete.backends.classical.shapes.symmetry import mirror, score_planes
from scenecomplete.backends.classical.shapes.volume import VoxelGrid, finish_occupancy, occupancy_to_mesh
from scenecomplete.model import CameraIntrinsics
from tests.backends.classical.tabletop_scenes import Primitive, render
from tests.backends.classical.test_generate import (
    EYE_45,
    TARGET,
    request_for,
    truth_in_camera,
    volume_iou,
    world_to_camera,
)

CAMERA = CameraIntrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)
BOX = Primitive("box", (0.08, 0.05, 0.06), (0.0, 0.0), (200, 30, 30), "red", yaw_deg=30.0)


def lone_mesh(mesh: trimesh.Trimesh, colour, eye, seed: int):
    """The generation request for one world-frame mesh alone on the table, seen from ``eye``
    (its mask: where it changes the noise-free depth), and the mesh in the camera frame."""
    scene = render([], np.random.default_rng(seed), eye=eye, target=TARGET, extra_meshes=[(mesh, colour)])
    bare = render([], np.random.default_rng(seed), eye=eye, target=TARGET, noise=False)
    exact = render(
        [], np.random.default_rng(seed), eye=eye, target=TARGET, extra_meshes=[(mesh, colour)], noise=False
    )
    mask = np.abs(exact.frame.depth - bare.frame.depth) > 0.002
    alone = type(scene)(frame=scene.frame, masks=mask[None], table_plane=scene.table_plane, objects=[])
    return request_for(alone), mesh.copy().apply_transform(world_to_camera(eye, TARGET))


@pytest.fixture(scope="module")
def box_observation():
    scene = render([BOX], np.random.default_rng(5), eye=EYE_45, target=TARGET)
    return ClassicalGenerateConfig().build().observe(request_for(scene))


# ---------------------------------------------------------------------------- support frame


def test_support_frame_stands_on_the_table_facing_away_from_the_camera():
    plane = np.array([0.0, -np.sqrt(0.5), -np.sqrt(0.5), 0.5])  # seen at 45 degrees
    points = np.array([[0.0, 0.1, 0.6], [0.02, 0.08, 0.62], [-0.01, 0.09, 0.61]])
    frame = support_frame(points, plane)
    r = frame.rotation
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r[:, 2], plane[:3])
    assert abs(frame.origin @ plane[:3] + plane[3]) < 1e-9
    assert frame.camera_center[0] < 0 and frame.camera_center[2] > 0
    assert np.allclose(frame.to_camera(frame.to_local(points)), points)
    assert np.allclose(frame.to_local(points)[:, 2], points @ plane[:3] + plane[3])


def test_support_frame_without_a_table_uses_the_image_up():
    frame = support_frame(np.array([[0.0, 0.0, 1.0], [0.0, 0.05, 1.0]]), None)
    assert not frame.has_table
    assert np.allclose(frame.rotation[:, 2], [0.0, -1.0, 0.0])
    assert frame.to_local(np.array([[0.0, 0.05, 1.0]]))[0, 2] == pytest.approx(0.0, abs=1e-3)


# ---------------------------------------------------------------------------- free space


def test_free_space_is_in_front_of_the_seen_surface_only():
    depth = np.full(CAMERA.shape, 1.0, np.float32)
    free = free_space_from_depth(depth, CAMERA, margin=0.01)
    on_axis = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.995], [0.0, 0.0, 1.2]])
    assert free.is_free(on_axis).tolist() == [True, False, False]
    outside = np.array([[5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert not free.is_free(outside).any()
    assert np.isnan(free.gap(outside)).all()


def test_free_space_fills_dropouts_with_the_background_but_not_inside_objects():
    depth = np.full(CAMERA.shape, 1.0, np.float32)
    depth[22:26, 30:34] = 0.0  # a small hole
    point = np.array([[0.0, 0.0, 0.5]])  # projects into the hole
    assert free_space_from_depth(depth, CAMERA).is_free(point).all()
    masks = np.zeros((1, *CAMERA.shape), bool)
    masks[0, 18:30, 26:38] = True
    assert not free_space_from_depth(depth, CAMERA, masks).is_free(point).any()


def test_free_space_keeps_silhouettes():
    depth = np.full(CAMERA.shape, 1.0, np.float32)
    depth[:, 32:] = 0.5  # a near wall on the right half
    free = free_space_from_depth(depth, CAMERA, margin=0.005)
    # A point one pixel left of the near wall's silhouette, a little behind that wall: the ray
    # there reached the far wall, but the silhouette pixel stands in for it, so not free.
    x = (31 - CAMERA.cx) * 0.52 / CAMERA.fx
    assert not free.is_free(np.array([[x, 0.0, 0.52]])).any()
    x = (20 - CAMERA.cx) * 0.52 / CAMERA.fx
    assert free.is_free(np.array([[x, 0.0, 0.52]])).all()  # far from the silhouette it is


# ---------------------------------------------------------------------------- voxels


def test_hull_footprint_covers_the_hull():
    grid = VoxelGrid(origin=np.array([-0.05, -0.05, 0.0025]), voxel=0.005, shape=(21, 21, 4))
    square = np.array([[-0.02, -0.02], [0.02, -0.02], [0.02, 0.02], [-0.02, 0.02]])
    cells = hull_footprint(square, grid)
    assert cells.sum() == pytest.approx(81, abs=10)  # 9 x 9 centres in a 4 cm square
    assert cells[10, 10] and not cells[0, 0]


def test_occupancy_mesh_is_closed_and_metric(box_observation):
    grid = box_observation.grid
    occupancy = np.zeros(grid.shape, bool)
    occupancy[4:14, 4:14, 0:10] = True
    mesh = occupancy_to_mesh(occupancy, box_observation)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(occupancy.sum() * grid.voxel**3, rel=0.15)


def test_finishing_carves_free_space_and_keeps_the_observed_surface(box_observation):
    obs = box_observation
    everything = np.ones(obs.grid.shape, bool)
    finished = finish_occupancy(everything, obs)
    assert not (finished & obs.free & ~obs.observed).any()
    assert finished[obs.observed].all()


def test_finishing_respects_the_floor(box_observation):
    obs = box_observation
    raised = type(obs)(**{**obs.__dict__, "floor": np.full(obs.grid.shape[:2], 0.03)})
    finished = finish_occupancy(np.ones(obs.grid.shape, bool), raised)
    _, _, zs = obs.grid.axes()
    assert not (finished[:, :, zs < 0.03] & ~obs.observed[:, :, zs < 0.03]).any()


# ---------------------------------------------------------------------------- families


def test_superquadric_recovers_the_box(box_observation):
    best = fit_best_superquadrics(box_observation)[0]
    # Semi-axes in some order: the 8 x 5 cm footprint and the 6 cm height.
    horizontal = sorted(best.semi_axes[:2] if best.mode == "upright" else best.semi_axes[1:])
    assert horizontal == pytest.approx([0.025, 0.04], abs=0.006)
    assert max(best.exponents) < 0.5  # box-like, not an ellipsoid


def test_mirror_is_an_involution_and_the_box_has_a_clean_symmetry_plane(box_observation):
    points = box_observation.points
    normal = np.array([0.6, 0.8])
    assert np.allclose(mirror(mirror(points, normal, 0.01), normal, 0.01), points)
    planes = score_planes(box_observation)
    best = planes[0]
    # Sensor noise puts some mirrored points a few millimetres into seen-empty space (the carve
    # margin is 3 mm); a wrong plane puts a large share of them there.
    assert best.violation < 0.15 and best.agreement > 0.3
    assert max(plane.violation for plane in planes) > 2 * best.violation


def test_cavity_is_found_in_a_cup_and_not_in_a_box(box_observation):
    assert cavity_fraction(box_observation) < 0.02
    outer = trimesh.creation.cylinder(radius=0.045, height=0.09, sections=48)
    inner = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)
    inner.apply_translation([0, 0, 0.006])
    cup = trimesh.boolean.difference([outer, inner], engine="manifold")
    cup.apply_translation([0, 0, 0.045])
    given, truth = lone_mesh(cup, (40, 160, 60), eye=(0.0, -0.3, 0.52), seed=6)  # 60 degrees: looking into it
    generator = ClassicalGenerateConfig().build()
    assert cavity_fraction(generator.observe(given)) > 0.09
    shell = generator.generate(given, seed=0).mesh  # auto: a vessel gets a shell
    solid = ClassicalGenerateConfig(families=("superquadric",)).build().generate(given, seed=0).mesh
    assert shell.is_watertight
    assert volume_iou(shell, truth) > volume_iou(solid, truth) + 0.1


def test_a_leaning_box_keeps_its_thickness_instead_of_growing_through_the_table():
    # Seen from above, a box leaning at 20 degrees shows one big face; nothing the camera saw
    # bounds its unseen thickness, except that no part of it lies below the table.
    box = trimesh.creation.box(extents=(0.16, 0.21, 0.06))
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(20.0), [1.0, 0.0, 0.0]))
    box.apply_translation([0.0, 0.0, -box.bounds[0, 2]])
    given, truth = lone_mesh(box, (40, 160, 60), eye=(0.0, -0.35, 0.5), seed=9)
    generator = ClassicalGenerateConfig(families=("superquadric",)).build()
    best = fit_best_superquadrics(generator.observe(given))[0]
    assert best.mode == "tilted"
    assert 2 * best.semi_axes.min() < 0.09
    assert volume_iou(generator.generate(given, seed=0).mesh, truth) > 0.7


def _ring_image(hole_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """A 60 px wide ring at 0.6 m whose 40 px hole shows something at ``hole_depth``."""
    rows, cols = np.mgrid[:100, :100]
    radius = np.hypot(rows - 50, cols - 50)
    ring = (radius <= 30) & (radius > 20)
    depth = np.full((100, 100), 0.9)
    depth[radius <= 30] = 0.6
    depth[radius <= 20] = hole_depth
    return depth, ring


def test_see_through_counts_a_ring_hole_that_shows_what_lies_behind():
    depth, ring = _ring_image(hole_depth=0.8)
    assert see_through_fraction(depth, ring) == pytest.approx(400 / 900, abs=0.03)
    depth[50, 50] = 0.0  # no depth return is nothing seen: still through the hole
    assert see_through_fraction(depth, ring) == pytest.approx(400 / 900, abs=0.03)


def test_see_through_ignores_a_hole_filled_from_the_front_and_a_solid_disc():
    depth, ring = _ring_image(hole_depth=0.55)  # something lying on top of it
    assert see_through_fraction(depth, ring) == 0.0
    depth, ring = _ring_image(hole_depth=0.6)
    disc = np.hypot(*np.mgrid[-50:50, -50:50]) <= 30
    assert see_through_fraction(depth, disc) == 0.0


def test_a_ring_lying_tilted_gets_a_shell_not_a_disc():
    # A lid's rim leaning on a block at 25 degrees: the camera sees the table through it, which
    # no solid-fill family can explain, whatever the tilt does to the height-map tests.
    ring = trimesh.creation.torus(major_radius=0.09, minor_radius=0.008, major_sections=48, minor_sections=12)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.radians(25.0), [1.0, 0.0, 0.0]))
    ring.apply_translation([0.0, 0.0, -ring.bounds[0, 2]])
    given, truth = lone_mesh(ring, (180, 40, 160), eye=(0.0, -0.35, 0.5), seed=8)
    generator = ClassicalGenerateConfig().build()
    assert generator.observe(given).see_through > 0.3
    shell = generator.generate(given, seed=0).mesh
    solid = ClassicalGenerateConfig(families=("superquadric",)).build().generate(given, seed=0).mesh
    assert shell.is_watertight
    assert shell.volume < 0.5 * solid.volume
    assert volume_iou(shell, truth) > volume_iou(solid, truth) + 0.1


def _disc_image(relief: float, tilt: float = 0.0) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    """A 60 px disc at 0.6 m whose centre lies ``relief`` metres farther than its edge (negative:
    nearer), on a plane whose depth grows by ``tilt`` metres per pixel to the right."""
    camera = CameraIntrinsics(fx=200.0, fy=200.0, cx=49.5, cy=49.5, width=100, height=100)
    rows, cols = np.mgrid[:100, :100]
    r2 = ((rows - 50) ** 2 + (cols - 50) ** 2) / 30.0**2
    disc = r2 <= 1.0
    depth = np.full((100, 100), 0.9)
    depth[disc] = 0.6 + tilt * (cols[disc] - 50) + relief * (1.0 - r2[disc])
    return depth, disc, camera


def test_seen_into_counts_the_inside_of_a_dish_not_a_dome_or_a_face():
    depth, disc, camera = _disc_image(relief=0.04)  # a dish seen into: its middle is 4 cm deep
    assert seen_into_fraction(depth, camera, disc) > 0.3  # is_thin_walled's threshold
    depth, disc, camera = _disc_image(relief=-0.04)  # a dome: its middle bulges towards the camera
    assert seen_into_fraction(depth, camera, disc) == 0.0
    depth, disc, camera = _disc_image(relief=0.0, tilt=0.001)  # a flat face, steeply inclined
    assert seen_into_fraction(depth, camera, disc) == 0.0


def test_a_vessel_tilted_towards_the_camera_gets_a_shell():
    # Tilted by 50 degrees, a bowl's low side is no rim around the height map, so the cavity
    # test misses it; the camera still sees into it, behind the plane of its silhouette's edge.
    outer = trimesh.creation.cylinder(radius=0.06, height=0.05, sections=48)
    inner = trimesh.creation.cylinder(radius=0.055, height=0.05, sections=48)
    inner.apply_translation([0, 0, 0.005])
    bowl = trimesh.boolean.difference([outer, inner], engine="manifold")
    bowl.apply_transform(trimesh.transformations.rotation_matrix(np.radians(50.0), [1.0, 0.0, 0.0]))
    bowl.apply_translation([0.0, 0.0, -bowl.bounds[0, 2]])
    given, truth = lone_mesh(bowl, (40, 160, 60), eye=(0.0, -0.35, 0.5), seed=7)
    generator = ClassicalGenerateConfig().build()
    observation = generator.observe(given)
    assert observation.seen_into > 0.5
    assert not is_thin_walled(observation, seen_into=1.0)  # no other test would call it a vessel
    assert observation.grid.voxel < 0.003  # thin-walled: observed on the finer grid
    shell = generator.generate(given, seed=0).mesh
    solid = ClassicalGenerateConfig(families=("superquadric",)).build().generate(given, seed=0).mesh
    assert shell.is_watertight
    assert volume_iou(shell, truth) > volume_iou(solid, truth) + 0.05


def test_auto_family_matches_truth_better_than_the_hull_on_a_box(box_observation):
    scene = render([BOX], np.random.default_rng(5), eye=EYE_45, target=TARGET)
    mesh = ClassicalGenerateConfig().build().generate(request_for(scene), seed=0).mesh
    assert volume_iou(mesh, truth_in_camera(BOX)) > 0.75


def test_local_thickness_tells_a_thin_bar_from_a_thick_disc():
    from scenecomplete.backends.classical.shapes.thickness import local_thickness

    region = np.zeros((120, 200), bool)
    region[55:61, 10:90] = True  # a bar 6 px wide
    yy, xx = np.mgrid[0:120, 0:200]
    region |= (yy - 60) ** 2 + (xx - 150) ** 2 <= 30**2  # a disc of radius 30 px
    thickness = local_thickness(region)
    assert thickness[~region].max() == 0
    assert 1.0 <= np.median(thickness[55:61, 20:80]) <= 3.5
    # The disc's rim is covered by the disc itself: thick everywhere, not only at its centre.
    assert thickness[60, 122] >= 30 / 1.35**2
    assert np.isinf(local_thickness(np.ones((300, 300), bool), largest=20.0)[150, 150])


def test_ray_reach_limits_thin_parts_only_inside_the_object():
    from scenecomplete.backends.classical.shapes.thickness import ray_reach

    intrinsics = CameraIntrinsics(fx=600.0, fy=600.0, cx=100.0, cy=60.0, width=200, height=120)
    depth = np.full((120, 200), 0.8, np.float32)
    masks = np.zeros((2, 120, 200), bool)
    masks[0, 55:61, 10:90] = True  # a thin stick
    yy, xx = np.mgrid[0:120, 0:200]
    masks[1] = (yy - 60) ** 2 + (xx - 150) ** 2 <= 30**2
    depth[masks[0]] = 0.6
    reach = ray_reach(depth, intrinsics, masks, 0, factor=1.5)
    assert np.isinf(reach[~masks[0]]).all()
    stick = reach[56:60, 20:80]
    # About 1.5 widths: 6 px at 0.6 m / 600 px is 6 mm.
    assert 0.002 <= np.median(stick) <= 0.015
    assert np.median(ray_reach(depth, intrinsics, masks, 1, factor=1.5)[masks[1]]) > 5 * np.median(stick)


def test_only_a_neighbour_no_taller_than_the_object_can_carry_it():
    from scenecomplete.backends.classical.shapes.floor import _could_carry

    rng = np.random.default_rng(0)
    flat_box = np.column_stack([rng.uniform(0, 0.1, 500), rng.uniform(0, 0.08, 500), rng.uniform(0.03, 0.04, 500)])
    ball_beside = np.column_stack([rng.uniform(0.1, 0.17, 300), rng.uniform(0, 0.07, 300), rng.uniform(0.0, 0.07, 300)])
    book_under = np.column_stack([rng.uniform(-0.02, 0.12, 300), rng.uniform(0, 0.1, 300), rng.uniform(0.0, 0.028, 300)])
    others = np.concatenate([ball_beside, book_under])
    labels = np.repeat([0, 1], 300)
    carriers = _could_carry(flat_box, others, labels)
    assert not carriers[:300].any() and carriers[300:].all()
