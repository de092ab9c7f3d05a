"""The classical amodal inpainter: depth-ordered occluders, completions into them, seed variety."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.inpaint import ClassicalInpaintConfig, complete_mask, occluder_masks
from scenecomplete.stages.contracts import Inpainter, SceneContext
from scenecomplete.stages.registry import load_backend_config
from scenecomplete.stages.shared import mask_iou
from tests.backends.classical.tabletop_scenes import Primitive, render

# A tall box half hidden behind a low wide box in front of it (camera at -y, looking +y).
HIDDEN_BOX = Primitive("box", (0.08, 0.06, 0.16), (0.0, 0.08), (220, 200, 40), "yellow", yaw_deg=10.0)
FRONT_BOX = Primitive("box", (0.07, 0.05, 0.12), (0.04, -0.01), (200, 30, 30), "red")
EYE = (0.0, -0.45, 0.35)
TARGET = (0.0, 0.05, 0.05)


@pytest.fixture(scope="module")
def occluded_scene():
    return render([HIDDEN_BOX, FRONT_BOX], np.random.default_rng(3), eye=EYE, target=TARGET)


@pytest.fixture(scope="module")
def true_amodal():
    alone = render([HIDDEN_BOX], np.random.default_rng(0), eye=EYE, target=TARGET, noise=False)
    return alone.masks[0]


@pytest.fixture(scope="module")
def context(occluded_scene):
    return SceneContext(frame=occluded_scene.frame, table_plane=occluded_scene.table_plane, masks=occluded_scene.masks)


def test_registered_config_builds_an_inpainter():
    config = load_backend_config("inpaint", "classical")
    assert isinstance(config, ClassicalInpaintConfig)
    assert isinstance(config.build(), Inpainter)


def test_the_scene_really_occludes(occluded_scene, true_amodal):
    assert mask_iou(occluded_scene.masks[0], true_amodal) < 0.85


def test_occluders_are_only_the_objects_in_front(occluded_scene):
    depth, masks = occluded_scene.frame.depth, occluded_scene.masks
    assert occluder_masks(depth, masks, 0).sum() == masks[1].sum()  # the front box hides the tall one
    assert not occluder_masks(depth, masks, 1).any()  # nothing hides the front box


def test_seed0_completes_the_occluded_box(context, occluded_scene, true_amodal):
    view = ClassicalInpaintConfig().build().inpaint(context, 0, seed=0)
    visible = occluded_scene.masks[0]
    assert view.mask.shape == visible.shape and view.mask.dtype == bool
    assert np.all(view.mask[visible])  # the visible mask is kept
    assert mask_iou(view.mask, true_amodal) > mask_iou(visible, true_amodal) + 0.02


def test_completion_only_claims_occluder_pixels(context, occluded_scene):
    inpainter = ClassicalInpaintConfig().build()
    visible, front = occluded_scene.masks
    unmeasured = occluded_scene.frame.depth == 0
    for seed in range(4):
        added = inpainter.inpaint(context, 0, seed).mask & ~visible
        assert np.all(front[added] | unmeasured[added]), seed


def test_seeds_give_different_completions(context):
    inpainter = ClassicalInpaintConfig().build()
    masks = [inpainter.inpaint(context, 0, seed).mask for seed in range(4)]
    assert len({m.tobytes() for m in masks}) >= 3
    assert all(m.sum() >= masks[0].sum() * 0.9 for m in masks)


def test_unoccluded_object_grows_only_into_its_depth_dropouts(context, occluded_scene):
    view = ClassicalInpaintConfig().build().inpaint(context, 1, seed=0)
    added = view.mask & ~occluded_scene.masks[1]
    assert np.all(occluded_scene.frame.depth[added] == 0)
    assert added.sum() < 0.05 * occluded_scene.masks[1].sum()


def test_appearance_is_the_object_on_white(context, occluded_scene):
    view = ClassicalInpaintConfig().build().inpaint(context, 0, seed=0)
    assert view.rgb.shape == occluded_scene.frame.rgb.shape and view.rgb.dtype == np.uint8
    assert np.all(view.rgb[~view.mask] == 255)
    visible = occluded_scene.masks[0]
    assert np.array_equal(view.rgb[visible], occluded_scene.frame.rgb[visible])
    added = view.mask & ~visible
    # Filled from the yellow box's own colours, not from the red occluder.
    assert view.rgb[added][:, 1].mean() > 100
    x0, y0, x1, y1 = view.crop
    assert view.mask[y0:y1, x0:x1].sum() == view.mask.sum()


def test_complete_mask_without_hidden_pixels_is_identity():
    own = np.zeros((20, 20), bool)
    own[5:10, 5:12] = True
    assert np.array_equal(complete_mask(own, np.zeros_like(own), seed=3), own)
