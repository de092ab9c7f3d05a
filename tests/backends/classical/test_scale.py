"""Classical scale: dense classical-descriptor matching between the crop and the mesh render."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.classical.scale import (
    ClassicalScaleConfig,
    ClassicalScaler,
    ScaleEstimationError,
)
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.render import render_mesh, render_meshes
from scenecomplete.geometry.transforms import look_at
from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame
from scenecomplete.stages.contracts import (
    AmodalView,
    GeneratedShape,
    GenerationInput,
    SceneContext,
)
from scenecomplete.stages.registry import load_backend_config

CAMERA = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
# A generator's own default camera: another resolution and focal length than the sensor's.
GENERATOR_CAMERA = CameraIntrinsics(fx=350.0, fy=350.0, cx=159.5, cy=159.5, width=320, height=320)


def on_table(mesh: trimesh.Trimesh, x: float, y: float) -> trimesh.Trimesh:
    placed = mesh.copy()
    placed.apply_translation([x, y, -placed.bounds[0, 2]])
    return placed


@pytest.fixture(scope="module")
def scene():
    """A box partly hidden behind a cylinder on a table, RealSense-like depth noise.

    Returns (context, meshes in the camera frame, amodal masks).
    """
    rng = np.random.default_rng(7)
    camera_from_world = np.linalg.inv(look_at(np.array([0.0, -0.45, 0.5]), np.array([0.0, 0.05, 0.0])))
    objects = [
        on_table(trimesh.creation.box((0.07, 0.05, 0.11)), -0.02, 0.12),
        on_table(trimesh.creation.cylinder(radius=0.035, height=0.09, sections=48), 0.0, 0.04),
    ]
    table = on_table(trimesh.creation.box((1.2, 1.0, 0.03)), 0.0, 0.1)
    table.apply_translation([0.0, 0.0, -0.03])
    in_camera = [m.copy().apply_transform(camera_from_world) for m in objects]
    colours = [(200, 40, 40), (40, 80, 200), (150, 120, 90)]
    placed = in_camera + [table.copy().apply_transform(camera_from_world)]
    for mesh, colour in zip(placed, colours, strict=True):
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*colour, 255], (len(mesh.vertices), 1)))
    view = render_meshes(placed, CAMERA)
    noisy = view.depth + rng.normal(0.0, 0.0015, view.depth.shape)
    depth = np.where(view.mask, np.round(noisy * 1000.0) / 1000.0, 0.0).astype(np.float32)
    frame = RGBDFrame(scene_id="scale-test", rgb=view.rgb, depth=depth, intrinsics=CAMERA)
    masks = np.stack([view.instance == k for k in range(len(objects))])
    context = SceneContext(frame=frame, table_plane=None, masks=masks)
    amodal = [render_mesh(m, CAMERA, np.eye(4)).mask for m in in_camera]
    return context, in_camera, amodal


def request_for(scene, index: int) -> GenerationInput:
    context, _, amodal = scene
    frame = context.frame
    return GenerationInput(
        object_index=index,
        context=context,
        amodal=AmodalView(mask=amodal[index], rgb=np.asarray(frame.rgb), crop=(0, 0, CAMERA.width, CAMERA.height)),
        points=backproject(frame.depth, CAMERA, context.masks[index]),
    )


def canonical_shape(mesh_in_camera: trimesh.Trimesh, factor: float) -> GeneratedShape:
    """The mesh as an image-to-3D model would return it: centred, turned, scaled by ``factor``,
    with the default view a camera that sees it as the observation does (same viewing ray)."""
    centre = mesh_in_camera.bounds.mean(axis=0)
    turn = trimesh.transformations.rotation_matrix(1.0, [0.3, 1.0, 0.2])
    mesh = mesh_in_camera.copy()
    mesh.apply_translation(-centre)
    mesh.apply_transform(turn.T)  # mesh frame = camera axes turned by `turn`
    mesh.apply_scale(factor)
    # The generator's camera looks straight at the object: rotate the viewing ray onto +z.
    ray = centre / np.linalg.norm(centre)
    axis = np.cross(ray, [0.0, 0.0, 1.0])
    aim = trimesh.transformations.rotation_matrix(np.arccos(ray[2]), axis)
    view = aim @ turn
    view[:3, 3] = aim[:3, :3] @ (factor * centre)
    return GeneratedShape(mesh=mesh, view_pose=Pose.from_matrix(view), view_intrinsics=GENERATOR_CAMERA, metric=False)


def estimator(**overrides) -> ClassicalScaler:
    return ClassicalScaleConfig(**overrides).build()


@pytest.mark.parametrize("index", [0, 1], ids=["occluded box", "cylinder"])
def test_metric_mesh_in_the_camera_frame_estimates_one(scene, index: int) -> None:
    _, meshes, _ = scene
    shape = GeneratedShape(mesh=meshes[index], view_pose=Pose.identity(), view_intrinsics=CAMERA, metric=True)
    estimate = estimator(trust_metric=False).estimate(request_for(scene, index), shape)
    assert estimate.estimated
    assert estimate.matches >= 100
    assert estimate.scale == pytest.approx(1.0, rel=0.05)


@pytest.mark.parametrize("index", [0, 1], ids=["occluded box", "cylinder"])
def test_half_size_mesh_from_another_camera_estimates_two(scene, index: int) -> None:
    _, meshes, _ = scene
    value = estimator().scale(request_for(scene, index), canonical_shape(meshes[index], 0.5))
    assert value == pytest.approx(2.0, rel=0.05)


def test_uncoloured_mesh_still_matches(scene) -> None:
    _, meshes, _ = scene
    plain = trimesh.Trimesh(meshes[0].vertices, meshes[0].faces)  # no colours: geometry only
    value = estimator().scale(request_for(scene, 0), canonical_shape(plain, 3.0))
    assert value == pytest.approx(1.0 / 3.0, rel=0.05)


def test_amodal_mask_that_misses_the_hidden_part_is_tolerated(scene) -> None:
    # An inpainter that did not complete the occluded box: amodal mask = visible mask. The
    # render's part that falls behind the occluder is left out of the silhouette alignment.
    context, meshes, _ = scene
    request = request_for(scene, 0)
    assert context.masks[0].sum() < 0.8 * request.amodal.mask.sum()  # the box is well hidden
    visible_only = GenerationInput(
        object_index=0,
        context=context,
        amodal=AmodalView(mask=context.masks[0], rgb=request.amodal.rgb, crop=request.amodal.crop),
        points=request.points,
    )
    assert estimator().scale(visible_only, canonical_shape(meshes[0], 0.5)) == pytest.approx(2.0, rel=0.05)


def test_metric_shape_is_passed_through_by_default(scene) -> None:
    _, meshes, _ = scene
    shape = GeneratedShape(mesh=meshes[0], view_pose=Pose.identity(), view_intrinsics=CAMERA, metric=True)
    estimate = estimator().estimate(request_for(scene, 0), shape)
    assert estimate.scale == 1.0 and not estimate.estimated
    assert "trust_metric" in estimate.reason


def out_of_view(mesh: trimesh.Trimesh, metric: bool) -> GeneratedShape:
    behind = np.eye(4)
    behind[2, 3] = -5.0  # the default view puts the mesh behind its camera: nothing to match
    return GeneratedShape(mesh=mesh, view_pose=Pose.from_matrix(behind), view_intrinsics=CAMERA, metric=metric)


def test_failed_matching_of_a_non_metric_shape_raises(scene) -> None:
    _, meshes, _ = scene
    with pytest.raises(ScaleEstimationError, match="not visible from its default view"):
        estimator().scale(request_for(scene, 0), out_of_view(meshes[0], metric=False))


def test_failed_matching_of_a_metric_shape_keeps_one_and_says_why(scene, caplog) -> None:
    _, meshes, _ = scene
    estimate = estimator(trust_metric=False).estimate(request_for(scene, 0), out_of_view(meshes[0], metric=True))
    assert estimate.scale == 1.0 and not estimate.estimated
    assert "estimate failed" in estimate.reason and "not visible" in estimate.reason
    assert "estimate failed" in caplog.text


def test_too_few_matches_is_an_error_not_a_guess(scene) -> None:
    _, meshes, _ = scene
    with pytest.raises(ScaleEstimationError, match="descriptor matches"):
        estimator(min_matches=100_000).scale(request_for(scene, 0), canonical_shape(meshes[0], 0.5))


def test_registered_under_the_scale_stage() -> None:
    config = load_backend_config("scale", {"backend": "classical", "trust_metric": False})
    assert isinstance(config, ClassicalScaleConfig) and not config.trust_metric
    assert isinstance(config.build(), ClassicalScaler)
