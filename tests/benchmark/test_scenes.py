"""Procedural scenes: determinism, physical plausibility, camera, ground truth, BOP round trip."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import open3d as o3d
import pytest
import trimesh

from scenecomplete.benchmark.render import NO_SURFACE, PALETTE, TABLE
from scenecomplete.benchmark.scenes import (
    BENCHMARK_SIDECAR,
    DEFAULT_SEEDS,
    TABLE_ID,
    SceneConfig,
    camera_on_sphere,
    d435_colour_intrinsics,
    generate_scene,
    table_plane_in_camera,
    write_benchmark_set,
)
from scenecomplete.datasets.meshes import object_mesh, object_mesh_in_camera
from scenecomplete.geometry.camera import backproject

SEEDS = (0, 1, 2, 3)
RESOLUTION = (160, 120)


@pytest.fixture(scope="module")
def scenes():
    return {seed: generate_scene(seed, n_objects=3, resolution=RESOLUTION) for seed in SEEDS}


def _scene_of(mesh: trimesh.Trimesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def _surface_points(mesh: trimesh.Trimesh, count: int = 6000) -> np.ndarray:
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return np.asarray(points)


def test_default_seeds():
    assert DEFAULT_SEEDS == tuple(range(20))


def test_d435_intrinsics():
    vga = d435_colour_intrinsics(640, 480)
    assert (vga.fx, vga.fy, vga.width, vga.height) == (615.0, 615.0, 640, 480)
    assert vga.cx == pytest.approx(320, abs=1) and vga.cy == pytest.approx(240, abs=1)
    hd = d435_colour_intrinsics(1280, 720)
    assert hd.fx == pytest.approx(922.5) and hd.cx == pytest.approx(640, abs=1)


def test_generation_is_deterministic(scenes):
    again = generate_scene(1, n_objects=3, resolution=RESOLUTION)
    first = scenes[1]
    assert [o.name for o in again.objects] == [o.name for o in first.objects]
    for a, b in zip(again.objects, first.objects, strict=True):
        assert np.array_equal(a.object_to_world, b.object_to_world)
        assert a.colour_name == b.colour_name
        assert np.array_equal(a.amodal_mask, b.amodal_mask)
    assert np.array_equal(again.camera_to_world, first.camera_to_world)
    assert np.array_equal(again.rgb, first.rgb)
    assert np.array_equal(again.depth, first.depth)
    assert [o.name for o in scenes[0].objects] != [o.name for o in scenes[1].objects]


def test_object_count_and_metadata(scenes):
    for scene in scenes.values():
        assert len(scene.objects) == 3
        names = [o.name for o in scene.objects]
        assert len(set(names)) == 3
        colours = [o.colour_name for o in scene.objects]
        assert len(set(colours)) == 3 and all(c in PALETTE for c in colours)
        for obj in scene.objects:
            assert obj.prompt.startswith(obj.colour_name + " ")
            assert obj.colour_rgb == PALETTE[obj.colour_name]


def test_objects_rest_on_the_table_or_on_each_other(scenes):
    for scene in scenes.values():
        meshes = [o.mesh_in_world() for o in scene.objects]
        for index, (obj, mesh) in enumerate(zip(scene.objects, meshes, strict=True)):
            lowest = float(mesh.bounds[0][2])
            assert lowest > -0.001, f"{obj.name} sinks into the table"
            assert obj.supported_by, f"{obj.name} floats"
            if TABLE_ID in obj.supported_by:
                assert lowest < 0.002
            for other in obj.supported_by:
                if other == TABLE_ID:
                    continue
                assert other < index, "an object rests on one placed before it"
                gap = _scene_of(meshes[other]).compute_distance(
                    o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32))
                )
                assert float(gap.numpy().min()) < 0.002, f"{obj.name} does not touch {scene.objects[other].name}"


def test_objects_touch_lean_and_stack(scenes):
    resting_on_others = touching_pairs = 0
    for scene in scenes.values():
        meshes = [o.mesh_in_world() for o in scene.objects]
        resting_on_others += sum(any(s != TABLE_ID for s in o.supported_by) for o in scene.objects)
        for i in range(len(meshes)):
            for j in range(i + 1, len(meshes)):
                gap = _scene_of(meshes[j]).compute_distance(
                    o3d.core.Tensor(np.asarray(meshes[i].vertices, dtype=np.float32))
                )
                touching_pairs += float(gap.numpy().min()) < 0.002
    assert resting_on_others >= 1
    assert touching_pairs >= 3


def test_no_interpenetration(scenes):
    for scene in scenes.values():
        meshes = [o.mesh_in_world() for o in scene.objects]
        for i, a in enumerate(meshes):
            points = _surface_points(a)
            for j, b in enumerate(meshes):
                if i == j:
                    continue
                other = _scene_of(b)
                inside = other.compute_occupancy(o3d.core.Tensor(points.astype(np.float32)), nsamples=3).numpy() > 0.5
                if inside.any():
                    depth = other.compute_distance(o3d.core.Tensor(points[inside].astype(np.float32))).numpy().max()
                    assert depth < 0.0015, f"seed {scene.seed}: objects {i} and {j} overlap by {depth * 1000:.1f} mm"


def test_visible_fractions_and_occlusion(scenes):
    fractions = []
    for scene in scenes.values():
        for obj in scene.objects:
            assert 0.0 <= obj.visible_fraction <= 1.0
            assert not np.any(obj.visible_mask & ~obj.amodal_mask)
            expected = obj.visible_mask.sum() / max(1, obj.amodal_mask.sum())
            assert obj.visible_fraction == pytest.approx(expected)
            assert obj.amodal_mask.any(), f"{obj.name} is out of view"
            fractions.append(obj.visible_fraction)
        masks = np.array([o.visible_mask for o in scene.objects])
        assert masks.sum(axis=0).max() <= 1, "visible masks are disjoint"
        for index, obj in enumerate(scene.objects):
            assert np.array_equal(obj.visible_mask, scene.instance == index)
    assert min(fractions) < 0.9, "some object is partly hidden in some scene"
    assert np.mean(np.array(fractions) < 0.98) >= 0.25, "occlusion is common, not an accident"


def test_camera_placement(scenes):
    config = SceneConfig()
    for scene in scenes.values():
        assert config.camera_elevation_deg[0] <= scene.camera_elevation_deg <= config.camera_elevation_deg[1]
        assert config.camera_distance_m[0] <= scene.camera_distance_m <= config.camera_distance_m[1]
        eye = scene.camera_to_world[:3, 3]
        offset = eye - scene.look_at_world
        assert np.linalg.norm(offset) == pytest.approx(scene.camera_distance_m)
        assert math.degrees(math.asin(offset[2] / np.linalg.norm(offset))) == pytest.approx(scene.camera_elevation_deg)
        forward = scene.camera_to_world[:3, 2]
        assert np.allclose(forward, -offset / np.linalg.norm(offset))
        rotation = scene.camera_to_world[:3, :3]
        assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.linalg.det(rotation) > 0


def test_camera_on_sphere_looks_at_the_target():
    target = np.array([0.1, -0.2, 0.05])
    pose = camera_on_sphere(target, elevation_deg=90.0, azimuth_deg=0.0, distance_m=0.5)
    assert np.allclose(pose[:3, 3], target + [0, 0, 0.5])
    assert np.allclose(pose[:3, 2], [0, 0, -1])
    plane = table_plane_in_camera(pose)
    assert np.allclose(plane, [0, 0, -1, 0.55])  # the table is 0.55 m ahead, normal towards the camera


def test_table_plane_and_poses_match_the_rendered_depth(scenes):
    for scene in scenes.values():
        table_points = backproject(scene.depth_exact, scene.intrinsics, mask=scene.instance == TABLE)
        plane = scene.table_plane_camera
        assert np.linalg.norm(plane[:3]) == pytest.approx(1.0)
        assert np.abs(table_points @ plane[:3] + plane[3]).max() < 1e-4
        assert plane[3] > 0, "the camera is above the table"
        world_to_camera = scene.world_to_camera
        for obj in scene.objects:
            assert np.allclose(obj.pose.as_matrix(), world_to_camera @ obj.object_to_world)
            seen = backproject(scene.depth_exact, scene.intrinsics, mask=obj.visible_mask)
            if len(seen):
                distance = _scene_of(obj.mesh_in_camera()).compute_distance(o3d.core.Tensor(seen.astype(np.float32)))
                assert float(distance.numpy().max()) < 1e-4


def test_noisy_depth_is_realistic(scenes):
    for scene in scenes.values():
        assert scene.depth.dtype == np.float32 and scene.depth.shape == (120, 160)
        exact, noisy = scene.depth_exact, scene.depth
        both = (exact > 0) & (noisy > 0)
        assert 0.85 < both.sum() / (exact > 0).sum() < 1.0, "a few returns are missing, most are not"
        assert np.abs(noisy[both] - exact[both]).mean() < 0.005
        assert not np.array_equal(noisy[both], exact[both])
        assert (scene.instance == NO_SURFACE).sum() == (exact == 0).sum()


def test_to_sample_gives_a_frame_and_ground_truth(scenes):
    scene = scenes[0]
    sample = scene.to_sample()
    assert sample.frame.scene_id == "synthetic-000000"
    assert np.array_equal(sample.frame.depth, scene.depth)
    assert sample.ground_truth is not None
    assert np.allclose(sample.ground_truth.table_plane, scene.table_plane_camera)
    for truth, obj in zip(sample.ground_truth.objects, scene.objects, strict=True):
        assert truth.name == obj.name and truth.object_id == obj.obj_id
        mesh = object_mesh_in_camera(truth)
        assert mesh.is_watertight
        assert np.allclose(mesh.vertices, obj.mesh_in_camera().vertices)


def test_bop_round_trip(tmp_path):
    from scenecomplete.datasets.bop import BopReader

    summaries = write_benchmark_set(str(tmp_path), seeds=[5, 6], resolution=RESOLUTION, n_objects=2)
    assert [s["bop_scene_id"] for s in summaries] == ["test-000000-000000", "test-000001-000000"]
    reader = BopReader(str(tmp_path))
    assert reader.scene_ids() == ["test-000000-000000", "test-000001-000000"]
    for index, seed in enumerate((5, 6)):
        scene = generate_scene(seed, n_objects=2, resolution=RESOLUTION)
        sample = reader.read(f"test-{index:06d}-000000")
        assert np.array_equal(sample.frame.rgb, scene.rgb)
        assert np.allclose(sample.frame.depth, scene.depth, atol=1e-4)
        assert sample.frame.intrinsics == scene.intrinsics
        truth = sample.ground_truth
        assert truth is not None and len(truth.objects) == len(scene.objects)
        assert np.allclose(truth.table_plane, scene.table_plane_camera, atol=1e-6)
        for read, obj in zip(truth.objects, scene.objects, strict=True):
            assert read.object_id == obj.obj_id and read.name == obj.name
            assert np.allclose(read.pose.as_matrix(), obj.pose.as_matrix(), atol=1e-6)
            assert np.array_equal(read.visible_mask, obj.visible_mask)
            assert np.array_equal(read.amodal_mask, obj.amodal_mask)
            assert read.visible_fraction == pytest.approx(obj.visible_fraction)
            mesh = object_mesh(read)
            assert mesh.is_watertight
            assert np.allclose(mesh.bounds, obj.mesh().bounds, atol=1e-6)
        sidecar = json.loads((tmp_path / "test" / f"{index:06d}" / BENCHMARK_SIDECAR).read_text())
        assert sidecar["seed"] == seed
        assert [o["colour_name"] for o in sidecar["objects"]] == [o.colour_name for o in scene.objects]


def test_rejects_an_empty_scene():
    with pytest.raises(ValueError, match="at least one object"):
        generate_scene(0, n_objects=0)


@pytest.mark.slow
def test_generation_time_at_vga_with_five_objects():
    generate_scene(0, n_objects=5)  # warm the in-process model caches
    started = time.perf_counter()
    for seed in range(1, 6):
        generate_scene(seed, n_objects=5)
    assert (time.perf_counter() - started) / 5 < 5.0
