"""The classical generator on synthetic tabletops: closed metric meshes that fill the object.

Scenes are ray-cast by ``tests.backends.classical.tabletop_scenes`` (table + trimesh primitives, RealSense-like noise);
volume IoU is measured by uniform sampling in the union of the two bounding boxes.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from scenecomplete.backends.classical.generate import FAMILIES, ClassicalGenerateConfig
from scenecomplete.backends.classical.inpaint import ClassicalInpaintConfig
from scenecomplete.geometry.camera import backproject
from scenecomplete.stages.contracts import GenerationInput, Generator, SceneContext
from scenecomplete.stages.registry import load_backend_config
from tests.backends.classical.tabletop_scenes import Primitive, look_at, render

EYE_45 = (0.0, -0.45, 0.49)  # 45 degrees above a target 4 cm over the table
TARGET = (0.0, 0.0, 0.04)
BOX = Primitive("box", (0.07, 0.05, 0.10), (0.0, 0.0), (200, 30, 30), "red", yaw_deg=25.0)
CYLINDER = Primitive("cylinder", (0.035, 0.12), (0.0, 0.0), (40, 70, 200), "blue")
BALL = Primitive("sphere", (0.04,), (0.0, 0.0), (40, 160, 60), "green")


def world_to_camera(scene_eye=EYE_45, target=TARGET) -> np.ndarray:
    return np.linalg.inv(look_at(np.array(scene_eye), np.array(target)))


def occupied(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    return scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32))).numpy() > 0


def volume_iou(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = 60000) -> float:
    low = np.minimum(a.bounds[0], b.bounds[0])
    high = np.maximum(a.bounds[1], b.bounds[1])
    points = np.random.default_rng(0).uniform(low, high, (samples, 3))
    in_a, in_b = occupied(a, points), occupied(b, points)
    return float((in_a & in_b).sum() / max((in_a | in_b).sum(), 1))


def request_for(scene, index: int = 0, seed: int = 0) -> GenerationInput:
    context = SceneContext(frame=scene.frame, table_plane=scene.table_plane, masks=scene.masks)
    amodal = ClassicalInpaintConfig().build().inpaint(context, index, seed)
    points = backproject(scene.frame.depth, scene.frame.intrinsics, scene.masks[index])
    return GenerationInput(object_index=index, context=context, amodal=amodal, points=points)


def truth_in_camera(primitive: Primitive) -> trimesh.Trimesh:
    mesh = primitive.mesh()
    mesh.apply_transform(world_to_camera())
    return mesh


@pytest.fixture(scope="module")
def generator():
    return ClassicalGenerateConfig().build()


@pytest.fixture(scope="module")
def box_scene():
    return render([BOX], np.random.default_rng(1), eye=EYE_45, target=TARGET)


@pytest.fixture(scope="module")
def cylinder_scene():
    return render([CYLINDER], np.random.default_rng(2), eye=EYE_45, target=TARGET)


def test_registered_config_builds_a_generator():
    config = load_backend_config("generate", "classical")
    assert isinstance(config, ClassicalGenerateConfig)
    assert isinstance(config.build(), Generator)


def test_unknown_family_is_a_config_error():
    with pytest.raises(ValueError, match="unknown families"):
        ClassicalGenerateConfig(families=("nerf",))


@pytest.mark.parametrize(("scene_name", "primitive"), [("box_scene", BOX), ("cylinder_scene", CYLINDER)])
def test_seed0_fills_an_unoccluded_primitive(request, generator, scene_name, primitive):
    scene = request.getfixturevalue(scene_name)
    shape = generator.generate(request_for(scene), seed=0)
    assert shape.metric and shape.mesh.is_watertight
    assert np.allclose(shape.view_pose.as_matrix(), np.eye(4))
    assert shape.view_intrinsics == scene.frame.intrinsics
    assert volume_iou(shape.mesh, truth_in_camera(primitive)) >= 0.7


def test_seed0_beats_hull_extrude_on_a_ball(generator):
    # A ball's hidden back and undercut are what extruding the visible points gets wrong.
    scene = render([BALL], np.random.default_rng(4), eye=EYE_45, target=TARGET)
    given = request_for(scene)
    plane = scene.table_plane
    dropped = given.points - (given.points @ plane[:3] + plane[3])[:, None] * plane[:3]
    hull_extrude = trimesh.convex.convex_hull(np.concatenate([given.points, dropped]))
    truth = truth_in_camera(BALL)
    ours = generator.generate(given, seed=0).mesh
    assert volume_iou(ours, truth) > volume_iou(hull_extrude, truth) + 0.05


def test_every_family_is_closed_and_above_the_table(box_scene):
    given = request_for(box_scene)
    plane = box_scene.table_plane
    for family in FAMILIES:
        mesh = ClassicalGenerateConfig(families=(family,)).build().generate(given, seed=0).mesh
        assert mesh.is_watertight, family
        assert mesh.volume > 0, family
        heights = mesh.vertices @ plane[:3] + plane[3]
        assert heights.min() > -0.002, family


def test_seeds_give_different_meshes(generator, box_scene):
    given = request_for(box_scene)
    volumes = [generator.generate(given, seed=s).mesh.volume for s in range(4)]
    assert len({round(v * 1e7) for v in volumes}) == 4


def test_seed_is_deterministic(generator, box_scene):
    given = request_for(box_scene)
    a, b = generator.generate(given, seed=1).mesh, generator.generate(given, seed=1).mesh
    assert np.array_equal(a.vertices, b.vertices)


def test_without_a_table_the_mesh_is_still_closed(generator, box_scene):
    given = request_for(box_scene)
    no_table = SceneContext(frame=given.context.frame, table_plane=None, masks=given.context.masks)
    shape = generator.generate(
        GenerationInput(object_index=0, context=no_table, amodal=given.amodal, points=given.points), seed=0
    )
    assert shape.mesh.is_watertight and shape.mesh.volume > 0


def test_too_few_points_is_an_error(generator, box_scene):
    given = request_for(box_scene)
    sparse = GenerationInput(object_index=0, context=given.context, amodal=given.amodal, points=given.points[:5])
    with pytest.raises(ValueError, match="too few observed points"):
        generator.generate(sparse, seed=0)


@pytest.mark.parametrize(
    "options",
    [{"grow": 0}, {"grow": 2}, {"grow_back": 2}, {"inflate": 0.003}, {"table_margin": 0.002}, {"snap": False}],
    ids=lambda options: next(iter(options)),
)
def test_optional_finishing_steps_keep_the_shape_closed_and_on_the_box(box_scene, generator, options):
    given = request_for(box_scene)
    default = generator.generate(given, seed=0).mesh
    varied = ClassicalGenerateConfig(**options).build().generate(given, seed=0).mesh
    assert varied.is_watertight
    assert volume_iou(varied, truth_in_camera(BOX)) >= 0.6
    # Growing, extending along the view and inflating only ever add volume.
    if options.get("grow", 1) > 1 or "grow_back" in options or "inflate" in options:
        assert varied.volume > default.volume
    if options.get("grow") == 0:
        assert varied.volume < default.volume
