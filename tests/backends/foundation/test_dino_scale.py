"""DINOv2 scale wiring on a tiny random DINOv2: descriptors, matching, lifting, errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.dino_scale import (
    Dinov2ScaleConfig,
    Dinov2Scaler,
    mutual_nearest_neighbours,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.render import render_meshes
from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame
from scenecomplete.stages.contracts import (
    AmodalView,
    GeneratedShape,
    GenerationInput,
    Scaler,
    SceneContext,
)
from scenecomplete.stages.registry import load_backend_config
from scenecomplete.stages.shared import ScaleEstimationError

pytest.importorskip("transformers")

CAMERA = CameraIntrinsics(fx=150.0, fy=150.0, cx=79.5, cy=59.5, width=160, height=120)
GENERATOR_CAMERA = CameraIntrinsics(fx=120.0, fy=120.0, cx=63.5, cy=63.5, width=128, height=128)


@pytest.fixture(scope="module")
def scene():
    """A red box 0.5 m in front of the camera, above a grey table; returns (request, box mesh in camera frame)."""
    box = trimesh.creation.box((0.08, 0.06, 0.05))
    box.apply_translation([0.0, 0.0, 0.5])
    table = trimesh.creation.box((1.0, 0.02, 1.0))
    table.apply_translation([0.0, 0.04, 0.6])
    for mesh, colour in ((box, (200, 40, 40)), (table, (150, 150, 150))):
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*colour, 255], (len(mesh.vertices), 1)))
    view = render_meshes([box, table], CAMERA)
    frame = RGBDFrame(scene_id="dino-test", rgb=view.rgb, depth=view.depth.astype(np.float32), intrinsics=CAMERA)
    masks = np.stack([view.instance == 0])
    rgb = np.full_like(view.rgb, 255)
    rgb[masks[0]] = view.rgb[masks[0]]
    request = GenerationInput(
        object_index=0,
        context=SceneContext(frame=frame, table_plane=None, masks=masks),
        amodal=AmodalView(mask=masks[0], rgb=rgb, crop=(0, 0, CAMERA.width, CAMERA.height)),
        points=backproject(frame.depth, CAMERA, masks[0]),
    )
    return request, box


def generated(box: trimesh.Trimesh, factor: float, *, metric: bool = False) -> GeneratedShape:
    """The box as a generator returns it: centred at the origin, ``factor`` times its size, seen from +z."""
    mesh = box.copy()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(factor)
    view = np.eye(4)
    view[2, 3] = 0.5 * factor  # the default camera sees it from the same relative distance
    return GeneratedShape(mesh=mesh, view_pose=Pose.from_matrix(view), view_intrinsics=GENERATOR_CAMERA, metric=metric)


@pytest.fixture
def config(tiny_dinov2_dir, test_device) -> Dinov2ScaleConfig:
    # Random weights: similarities mean nothing, so every mutual match is kept.
    return Dinov2ScaleConfig(dinov2_dir=str(tiny_dinov2_dir), device=test_device, resolution=112, min_similarity=-1.0)


def test_registered_under_the_scale_stage(config):
    loaded = load_backend_config("scale", {"backend": "dinov2", **config.model_dump()})
    assert loaded == config


def test_descriptors_are_unit_vectors_on_the_patch_grid(config, scene):
    request, _ = scene
    scaler = config.build()
    descriptors = scaler.describe(request.amodal.rgb, request.amodal.mask)
    grid_h, grid_w, dim = descriptors.features.shape
    assert max(grid_h, grid_w) == 112 // 14 and dim == 16
    assert np.allclose(np.linalg.norm(descriptors.features, axis=-1), 1.0, atol=1e-5)
    assert descriptors.centres.shape == (grid_h, grid_w, 2)
    # Patch centres lie in the crop around the object, in full-image pixels.
    _, xs = np.nonzero(request.amodal.mask)
    assert descriptors.centres[..., 0].min() >= xs.min() - 0.2 * (xs.max() - xs.min()) - 1
    assert descriptors.centres[..., 0].max() <= xs.max() + 0.2 * (xs.max() - xs.min()) + 1


def test_matches_lift_to_equal_length_point_sets(config, scene):
    request, box = scene
    observed, generated_points = config.build().match(request, generated(box, 2.0))
    assert observed.shape == generated_points.shape and observed.shape[1] == 3 and len(observed) >= 3
    # Observed points are on the box in the camera frame; generated ones on the mesh, in its frame.
    assert np.all(np.abs(observed - [0.0, 0.0, 0.5]) < 0.1)
    assert np.all(np.abs(generated_points) <= np.array([0.08, 0.06, 0.05]) + 1e-6)


def test_a_non_metric_shape_gets_a_finite_positive_scale(config, scene):
    request, box = scene
    scaler = config.build()
    assert isinstance(scaler, Scaler)
    estimate = scaler.estimate(request, generated(box, 2.0))
    assert estimate.estimated and estimate.matches >= config.min_matches
    assert np.isfinite(estimate.scale) and estimate.scale > 0
    # Random descriptors pair arbitrary patches, but both point sets span the same box: the
    # ratio of spreads cannot be far from the truth (0.5).
    assert 0.1 < estimate.scale < 2.5


def test_a_metric_shape_is_passed_through_or_estimated(config, scene):
    request, box = scene
    shape = generated(box, 1.0, metric=True)
    assert config.build().scale(request, shape) == 1.0
    check = config.model_copy(update={"trust_metric": False}).build().estimate(request, shape)
    assert check.estimated and np.isfinite(check.scale)


def test_too_few_matches_is_an_error_not_a_guess(config, scene):
    request, box = scene
    strict = Dinov2ScaleConfig(**{**config.model_dump(), "min_matches": 10_000}).build()
    with pytest.raises(ScaleEstimationError, match="DINOv2 patch matches"):
        strict.estimate(request, generated(box, 2.0))


def test_an_invisible_mesh_is_an_error(config, scene):
    request, box = scene
    shape = generated(box, 2.0)
    behind = np.eye(4)
    behind[2, 3] = -5.0
    hidden = GeneratedShape(
        mesh=shape.mesh, view_pose=Pose.from_matrix(behind), view_intrinsics=GENERATOR_CAMERA, metric=False
    )
    with pytest.raises(ScaleEstimationError, match="not visible"):
        config.build().estimate(request, hidden)


def test_model_loads_once_and_is_released(config, scene, monkeypatch):
    _common.release()
    loads = []
    load = Dinov2Scaler._load
    monkeypatch.setattr(Dinov2Scaler, "_load", lambda self: loads.append(1) or load(self))
    request, box = scene
    first, second = config.build(), config.model_copy(update={"min_matches": 5}).build()
    first.estimate(request, generated(box, 2.0))
    second.estimate(request, generated(box, 3.0))
    assert len(loads) == 1
    assert first.release() == 1 and first.release() == 0


def test_mutual_nearest_neighbours():
    a = np.array([[1.0, 0.0], [0.0, 1.0], [0.7071, 0.7071]])
    b = np.array([[0.0, 1.0], [1.0, 0.0]])
    rows, cols = mutual_nearest_neighbours(a, b, min_similarity=0.0)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]
    assert len(mutual_nearest_neighbours(a, b, min_similarity=1.5)[0]) == 0
    assert len(mutual_nearest_neighbours(a[:0], b, min_similarity=0.0)[0]) == 0


def test_missing_weights_say_what_to_download(no_weights_anywhere):
    with pytest.raises(BackendUnavailable, match=r"Dinov2ScaleConfig.dinov2_dir.*facebook/dinov2-small"):
        Dinov2ScaleConfig(device="cpu").build()


def test_key_version_carries_the_weights_digest(config):
    assert config.key_version().startswith("1+dinov2_dir.")
    assert "dinov2_dir" not in config.key_params() and config.key_params()["resolution"] == 112
