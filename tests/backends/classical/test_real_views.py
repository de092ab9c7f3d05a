"""The tabletop analysis on what real views hold and the generated scenes did not: a table
standing on the floor, large frames, printed objects, bowls seen into, and depth edges a
sensor smoothed into ramps."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.backends.classical.tabletop import TabletopParams, analyze_tabletop
from scenecomplete.backends.classical.tabletop.merge import merge_regions, occluding_steps
from scenecomplete.backends.classical.tabletop.support import _depth_fattened
from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.geometry.plane import plane_angle_deg
from scenecomplete.model import CameraIntrinsics, RGBDFrame
from tests.backends.classical.tabletop_scenes import Primitive, cluttered_scene, look_at, render

RED_BOX = Primitive("box", (0.07, 0.05, 0.10), (-0.06, 0.02), (200, 30, 30), "red")
BLUE_CYLINDER = Primitive("cylinder", (0.03, 0.12), (0.07, 0.05), (40, 70, 200), "blue")


def best_iou(objects, truth: np.ndarray) -> float:
    return max(((o.mask & truth).sum() / max(1, (o.mask | truth).sum()) for o in objects), default=0.0)


def test_a_small_table_standing_on_the_floor_is_the_support():
    """The floor fills more of the view than the table top, but the objects stand on the top."""
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.02))
    floor.apply_translation([0.0, 0.5, -0.46])
    top = trimesh.creation.box(extents=(0.40, 0.30, 0.03))
    top.apply_translation([0.0, 0.05, -0.015])
    scene = render(
        [RED_BOX, BLUE_CYLINDER],
        np.random.default_rng(0),
        table=False,
        extra_meshes=[(floor, (60, 70, 90)), (top, (170, 140, 100))],
        eye=(0.0, -0.55, 0.65),
        target=(0.0, 0.1, -0.1),
    )
    analysis = analyze_tabletop(scene.frame)
    assert analysis.table_plane is not None
    # The camera is 0.65 m above the table top and 1.10 m above the floor.
    assert abs(analysis.table_plane[3] - 0.65) < 0.02
    assert "above a larger plane" in analysis.message
    assert len(analysis.objects) == 2
    assert min(best_iou(analysis.objects, m) for m in scene.masks) >= 0.7
    # Without the search for a support surface above the largest plane, the floor is taken.
    floor_only = analyze_tabletop(scene.frame, TabletopParams(support_candidates=1))
    assert abs(floor_only.table_plane[3] - 1.10) < 0.03


def render_pose(*, eye, target) -> np.ndarray:
    """4x4 world-to-camera transform of the test renderer's camera."""
    return np.linalg.inv(look_at(np.array(eye), np.array(target)))


def test_a_large_frame_is_analysed_subsampled_with_full_size_masks():
    scene = cluttered_scene(np.random.default_rng(0))
    frame = scene.frame
    k = frame.intrinsics
    big = RGBDFrame(
        scene_id="big",
        rgb=np.repeat(np.repeat(frame.rgb, 2, axis=0), 2, axis=1),
        depth=np.repeat(np.repeat(frame.depth, 2, axis=0), 2, axis=1),
        intrinsics=CameraIntrinsics(
            fx=2 * k.fx, fy=2 * k.fy, cx=2 * k.cx + 0.5, cy=2 * k.cy + 0.5, width=2 * k.width, height=2 * k.height
        ),
    )
    small = analyze_tabletop(frame)
    analysis = analyze_tabletop(big)
    assert "1/2 resolution" in analysis.message
    assert len(analysis.objects) == len(small.objects) == 4
    assert all(o.mask.shape == big.shape for o in analysis.objects)
    truths = [np.repeat(np.repeat(m, 2, axis=0), 2, axis=1) for m in scene.masks]
    assert min(best_iou(analysis.objects, m) for m in truths) >= 0.8
    assert plane_angle_deg(analysis.table_plane, small.table_plane) < 0.5
    # Analysed at full size, the same frame's finer pixels give other edge scales.
    assert "resolution" not in analyze_tabletop(big, TabletopParams(analysis_max_size=2000)).message


def test_a_printed_box_is_one_object():
    """A label covering most of a box's front face, barely proud of it: colour alone changes."""
    box = Primitive("box", (0.10, 0.06, 0.14), (0.0, 0.05), (200, 30, 30), "red")
    label = trimesh.creation.box(extents=(0.08, 0.002, 0.09))
    label.apply_translation([0.0, 0.05 - 0.03 - 0.0005, 0.07])
    scene = render([box], np.random.default_rng(0), extra_meshes=[(label, (240, 230, 60))])
    analysis = analyze_tabletop(scene.frame)
    assert len(analysis.objects) == 1
    # The box's mask holds only the pixels where the box itself (not the label) was hit.
    assert (analysis.objects[0].mask & scene.masks[0]).sum() >= 0.9 * scene.masks[0].sum()
    assert analysis.objects[0].mask.sum() >= 1.5 * scene.masks[0].sum()


def test_a_workspace_box_makes_what_lies_outside_it_background():
    """A robot's base, a bin beside the table: the user knows where the workspace is."""
    beside = Primitive("box", (0.08, 0.08, 0.12), (0.26, 0.12), (60, 160, 60), "green")
    scene = render([RED_BOX, BLUE_CYLINDER, beside], np.random.default_rng(0))
    assert len(analyze_tabletop(scene.frame).objects) == 3
    points = pixel_rays(scene.frame.intrinsics) * scene.frame.depth[..., None]
    inside = points[(scene.masks[0] | scene.masks[1]) & scene.frame.valid_depth]
    low, high = inside.min(axis=0) - 0.05, inside.max(axis=0) + 0.05
    low[2], high[2] = 0.0, 2.0  # the whole depth range: the table behind the objects too
    box = tuple(float(v) for pair in zip(low, high, strict=True) for v in pair)
    analysis = analyze_tabletop(scene.frame, TabletopParams(workspace_box=box))
    assert analysis.table_plane is not None
    assert len(analysis.objects) == 2
    assert min(best_iou(analysis.objects, m) for m in scene.masks[:2]) >= 0.8
    with pytest.raises(ValueError, match="workspace_box"):
        TabletopParams(workspace_box=(0.1, -0.1, 0.0, 1.0, 0.0, 1.0))


def test_a_bowl_seen_into_is_one_object():
    """Its front wall hides the inside's lower part across the rim: a depth step within one object."""
    bowl = Primitive("bowl", (0.08, 0.06), (0.05, 0.1), (220, 180, 40), "yellow")
    scene = render([bowl], np.random.default_rng(0), eye=(0.0, -0.45, 0.35))
    analysis = analyze_tabletop(scene.frame)
    assert len(analysis.objects) == 1
    assert best_iou(analysis.objects, scene.masks[0]) >= 0.9
    # Without the seen-into merge the front wall is an object of its own.
    assert len(analyze_tabletop(scene.frame, TabletopParams(seen_into_solidity=1.5)).objects) == 2


def test_a_smoothed_depth_step_is_occluding_and_a_convex_crease_is_not():
    width = 40
    u = np.arange(width, dtype=np.float32)
    labels = np.where(u < 20, 1, 2)[None, :].repeat(5, axis=0).astype(np.int32)
    # A near surface at 0.70 m meeting a far one at 0.78 m through a 6-pixel ramp.
    ramp = np.interp(u, [0, 17, 23, width - 1], [0.70, 0.70, 0.78, 0.78]).astype(np.float32)
    # A box's edge facing the camera: depth grows away from the edge on both sides.
    crease = (0.70 + 0.002 * np.abs(u - 19.5)).astype(np.float32)
    # Print on one slanted face: a steady slope and nothing else.
    slope = (0.70 + 0.002 * u).astype(np.float32)
    params = TabletopParams()
    for depth, expected in ((ramp, True), (crease, False), (slope, False)):
        steps, first_front, second_front = occluding_steps(np.repeat(depth[None], 5, axis=0), labels, 1, params)
        assert steps[:, 19].all() == expected
        assert not steps[:, :15].any() and not steps[:, 24:].any()
        # At the ramp the near side (the first) is in front; elsewhere nobody is.
        assert first_front[:, 19].all() == expected and not second_front.any()


def _box_heights(fatten_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Heights above the table (metres) of a 10 cm box on a table, 60 px square, and the mask of
    its colour outline; ``fatten_px``: how far the box's depth spills over the table beside it."""
    height = np.zeros((160, 160), np.float32)
    coloured = np.zeros((160, 160), bool)
    coloured[50:110, 50:110] = True
    reach = slice(50 - fatten_px, 110 + fatten_px)
    height[reach, reach] = 0.10
    return height, coloured


@pytest.mark.parametrize(("fatten_px", "fattened"), [(0, False), (1, False), (6, True)])
def test_depth_outlines_are_fattened_only_where_the_depth_spills_beside_the_colour(fatten_px, fattened):
    height, coloured = _box_heights(fatten_px)
    valid = np.ones_like(coloured)
    assert _depth_fattened(height, coloured, valid & ~coloured, 0.006, 0.25) is fattened


def test_a_box_beside_a_plate_is_not_taken_for_fattened_depth():
    """The plate under the box's left side rises beside it as much as a little further away:
    that is the plate, not the sensor's spill, so the band beside the box counts no halo."""
    height, coloured = _box_heights(0)
    plate = np.zeros_like(coloured)
    plate[20:140, 20:75] = True
    height[plate & ~coloured] = 0.015
    valid = np.ones_like(coloured)
    assert not _depth_fattened(height, coloured, valid & ~coloured, 0.006, 0.25)
    # The same box with its depth spilling 6 px on the free side is fattened.
    height[50:110, 110:116] = 0.10
    height[44:50, 50:116] = 0.10
    height[110:116, 50:116] = 0.10
    assert _depth_fattened(height, coloured, valid & ~coloured, 0.006, 0.25)


def test_depth_fattening_unmeasured_without_an_object_on_the_table():
    height, coloured = _box_heights(6)
    # The box stands on a plate: what lies beyond its band is not the table.
    height[20:140, 20:140] = np.maximum(height[20:140, 20:140], 0.015)
    valid = np.ones_like(coloured)
    assert _depth_fattened(height, coloured, valid & ~coloured, 0.006, 1.0)
    assert _depth_fattened(np.zeros_like(height), np.zeros_like(coloured), valid, 0.006, 1.0)


def _merged_labels(shared_px: int) -> np.ndarray:
    """A 60x30 px body and a 4x30 px bar of a similar colour (a cap's, or another object's)
    beside its right end, overlapping its rows by ``shared_px``; flat depth, no creases."""
    labels = np.zeros((90, 90), np.int32)
    labels[20:50, 10:70] = 1
    labels[50 - shared_px : 80 - shared_px, 70:74] = 2
    rgb = np.zeros((90, 90, 3), np.float32)
    rgb[labels == 1] = (200, 160, 40)
    rgb[labels == 2] = (150, 80, 40)  # colour distance 15.5: alike, not the same colour
    depth = np.where(labels > 0, 0.7, 0.0).astype(np.float32)
    none = np.zeros(labels.shape, bool)
    return merge_regions(
        labels, depth=depth, height=None, jump=none, concave=none, rgb=rgb, fragment_pixels=200, params=TabletopParams()
    )


@pytest.mark.parametrize(("shared_px", "regions"), [(2, 2), (20, 1)])
def test_a_part_joins_its_body_along_its_outline_but_not_at_its_tip(shared_px, regions):
    merged = _merged_labels(shared_px)
    assert np.unique(merged[merged > 0]).size == regions
