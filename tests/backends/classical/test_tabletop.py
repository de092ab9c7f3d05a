"""The shared tabletop analysis on synthetic RGB-D frames: table plane, objects, masks, cache."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.tabletop import (
    TabletopParams,
    analyze_tabletop,
    cached_tabletop_analysis,
    clear_tabletop_cache,
    colour_distance,
    dominant_colour,
)
from scenecomplete.backends.classical.tabletop.complete import complete_masks
from scenecomplete.geometry.plane import plane_angle_deg
from scenecomplete.model import RGBDFrame
from scenecomplete.stages.shared import mask_iou
from tests.backends.classical.tabletop_scenes import (
    Primitive,
    cluttered_scene,
    empty_table_scene,
    flush_boxes_scene,
    no_plane_scene,
    render,
    wall_scene,
)


@pytest.fixture(scope="module")
def cluttered():
    scene = cluttered_scene(np.random.default_rng(0))
    return scene, analyze_tabletop(scene.frame)


def best_iou_per_truth(objects, truth_masks) -> np.ndarray:
    """``(K,)`` best IoU of each ground-truth mask with any found mask."""
    return np.array([max((mask_iou(o.mask, t) for o in objects), default=0.0) for t in truth_masks])


# ------------------------------------------------------------------------- the table


def test_table_plane_recovered(cluttered):
    scene, analysis = cluttered
    assert analysis.table_plane is not None
    assert analysis.table_plane.shape == (4,)
    assert plane_angle_deg(analysis.table_plane, scene.table_plane) < 2.0
    assert abs(analysis.table_plane[3] - scene.table_plane[3]) < 0.005
    assert analysis.table_plane[3] > 0  # normal up, towards the camera


def test_no_plane_frame_has_no_table():
    analysis = analyze_tabletop(no_plane_scene(np.random.default_rng(0)).frame)
    assert analysis.table_plane is None
    assert "no table plane" in analysis.message


def test_empty_table_has_no_objects():
    scene = empty_table_scene(np.random.default_rng(0))
    analysis = analyze_tabletop(scene.frame)
    assert analysis.table_plane is not None
    assert analysis.objects == []
    assert "nothing stands on the table" in analysis.message


def test_wall_behind_the_table_is_not_an_object():
    scene = wall_scene(np.random.default_rng(0))
    analysis = analyze_tabletop(scene.frame)
    assert len(analysis.objects) == 2
    assert best_iou_per_truth(analysis.objects, scene.masks).min() >= 0.8


# ------------------------------------------------------------------------- the objects


def test_objects_counted_and_masks_match(cluttered):
    scene, analysis = cluttered
    assert len(analysis.objects) == len(scene.objects) == 4
    ious = best_iou_per_truth(analysis.objects, scene.masks)
    # Red box and blue cylinder touch; the green ball occludes the yellow box.
    assert ious.min() >= 0.8, ious


def test_masks_disjoint_scores_in_range(cluttered):
    _, analysis = cluttered
    stacked = np.stack([o.mask for o in analysis.objects])
    assert stacked.dtype == bool and stacked.shape[1:] == (480, 640)
    assert stacked.sum(axis=0).max() == 1
    scores = [o.score for o in analysis.objects]
    assert all(0.0 <= s <= 1.0 for s in scores)
    assert scores == sorted(scores, reverse=True)


def test_objects_named_by_colour_and_shape(cluttered):
    scene, analysis = cluttered
    for truth, primitive in zip(scene.masks, scene.objects, strict=True):
        found = max(analysis.objects, key=lambda o: mask_iou(o.mask, truth))
        assert found.colour == primitive.colour_name
    names = {o.name for o in analysis.objects}
    assert names == {"red box", "blue cylinder", "yellow box", "green round object"}


def test_flush_boxes_stay_two():
    """Two boxes whose front faces are one plane: no depth or crease between them.

    Geometry decides first (real objects are printed, so colour alone may not cut), but the
    union of the two has a notch that neither box has: it does not complete one solid.
    """
    scene = flush_boxes_scene(np.random.default_rng(1))
    analysis = analyze_tabletop(scene.frame)
    assert len(analysis.objects) == 2
    assert best_iou_per_truth(analysis.objects, scene.masks).min() >= 0.8
    # Merging whatever stays compact, without asking whether the union completes its parts.
    assert len(analyze_tabletop(scene.frame, TabletopParams(solidity_tolerance=1.0)).objects) == 1


def test_pixels_without_depth_stay_in_the_mask(cluttered):
    """A hole in the depth (a specular spot) inside an object is still part of its mask."""
    scene, _ = cluttered
    depth = scene.frame.depth.copy()
    truth = scene.masks[0]  # the red box
    rows, cols = np.nonzero(truth)
    centre_v, centre_u = int(np.median(rows)), int(np.median(cols))
    hole = np.zeros_like(truth)
    hole[centre_v - 6 : centre_v + 6, centre_u - 6 : centre_u + 6] = True
    hole &= truth
    depth[hole] = 0.0
    frame = RGBDFrame(scene_id="holes", rgb=scene.frame.rgb, depth=depth, intrinsics=scene.frame.intrinsics)
    analysis = analyze_tabletop(frame)
    red = max(analysis.objects, key=lambda o: mask_iou(o.mask, truth))
    assert red.mask[hole].mean() > 0.9
    assert mask_iou(red.mask, truth) >= 0.8


@pytest.mark.parametrize(("floor_colour", "filled"), [((235, 235, 230), True), ((120, 120, 120), False)])
def test_a_plates_floor_at_table_height_joins_its_rim_but_the_table_in_a_hoop_does_not(floor_colour, filled):
    """Only the raised rim passes the depth threshold; what it encloses is the plate's floor
    when it has the rim's colour, and the table seen through a hoop when it has the table's."""
    labels = np.zeros((120, 120), np.int32)
    yy, xx = np.mgrid[:120, :120]
    radius = np.hypot(yy - 60, xx - 60)
    labels[(radius >= 30) & (radius < 45)] = 1
    rgb = np.full((120, 120, 3), 120, np.float32)  # the table
    rgb[labels == 1] = (225, 225, 222)  # the rim, a little shaded
    rgb[radius < 30] = floor_colour
    table_pixels = labels == 0
    completed = complete_masks(labels, np.ones_like(table_pixels), table_pixels, rgb, TabletopParams())
    assert bool((completed[radius < 22] == 1).all()) == filled
    assert not completed[radius > 55].any()


# ------------------------------------------------------------------------- the cache


def test_cache_shares_one_analysis_per_frame_and_params(cluttered):
    scene, _ = cluttered
    clear_tabletop_cache()
    first = cached_tabletop_analysis(scene.frame)
    assert cached_tabletop_analysis(scene.frame, TabletopParams()) is first
    assert not first.objects[0].mask.flags.writeable  # shared, so read-only
    other = cached_tabletop_analysis(scene.frame, TabletopParams(seed=1))
    assert other is not first
    clear_tabletop_cache()
    assert cached_tabletop_analysis(scene.frame) is not first


# ------------------------------------------------------------------------- colours


@pytest.mark.parametrize(
    "rgb, name",
    [
        ((200, 30, 35), "red"),
        ((240, 130, 25), "orange"),
        ((235, 205, 40), "yellow"),
        ((40, 160, 60), "green"),
        ((35, 75, 200), "blue"),
        ((125, 50, 160), "purple"),
        ((245, 150, 170), "pink"),
        ((120, 75, 40), "brown"),
        ((235, 235, 230), "white"),
        ((128, 128, 128), "grey"),
        ((25, 25, 30), "black"),
    ],
)
def test_dominant_colour_names(rgb, name):
    shades = np.array([np.array(rgb) * f for f in (0.8, 0.9, 1.0)]).clip(0, 255).astype(np.uint8)
    assert dominant_colour(shades) == name


def test_colour_distance_tolerates_shading_not_hue():
    red = np.array([200.0, 30.0, 35.0])
    assert colour_distance(red, 0.45 * red) < 10.0  # the same red, lit and in shade
    assert colour_distance(red, [35.0, 75.0, 200.0]) > 30.0
    assert colour_distance([235.0, 235.0, 230.0], [30.0, 30.0, 32.0]) > 10.0  # white vs black


def test_an_object_cut_in_two_by_a_nearer_one_is_one_object():
    # A bottle standing in front of a long box hides its middle (about 40 px at this distance).
    long_box = Primitive("box", (0.30, 0.05, 0.05), (0.0, 0.10), (220, 200, 40), "yellow")
    bottle = Primitive("cylinder", (0.018, 0.14), (0.0, 0.0), (40, 70, 200), "blue")
    scene = render([long_box, bottle], np.random.default_rng(0))
    analysis = analyze_tabletop(scene.frame)
    assert len(analysis.objects) == 2
    assert best_iou_per_truth(analysis.objects, scene.masks).min() >= 0.8
    # Bridging only narrower occluders leaves the box in two pieces.
    assert len(analyze_tabletop(scene.frame, TabletopParams(bridge_gap_fraction=0.03)).objects) == 3
