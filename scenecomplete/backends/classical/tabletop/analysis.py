"""The tabletop analysis, stage by stage.

One call finds the table plane and splits what stands on it into objects, class-agnostically:

0. **Size**: frames larger than VGA are analysed subsampled (masks scaled back up).
1. **Table**: RANSAC planes on the back-projected depth (hypotheses scored on a subsample),
   refined by least squares, normal towards the camera, inlier band following the depth noise
   (which grows with z^2). The support surface is preferred over an object's face by
   penalising planes with many points behind them; a plane counts as a surface only if its
   inliers' normals agree with it (a large ball filling the view has a band of points near
   some plane too). The table is the plane that carries the objects: the largest one, unless a
   parallel plane well above it covers a table's area (a table standing on the floor). Its
   extent is made of the upward-facing, table-coloured regions at its height that carry
   things (not the other benches of a lab, not the bench around a mat). Without a table the
   analysis goes on over the whole frame and says so in its message.
2. **Foreground**: points 6 mm to 0.5 m above the table whose drop onto the plane lands on the
   table (not a wall or the floor beyond it), plus flat things barely above the depth noise
   (a fork, a lid) that a Gaussian model of the table's colour (around its commonest colour)
   rejects. Table-coloured pixels beside the table's surface that read a little above it are
   the table seen through the sensor's smoothed depth edge (a halo), not the object.
3. **Over-segmentation** in image space: connected components of the foreground pixels that
   lie on no edge, where an edge is a depth discontinuity (relative to depth), a concave
   crease (the convexity criterion of LCCP, Stein et al. 2014, on finite-difference normals:
   ``(n_b - n_a) . (x_b - x_a) < 0``), or a colour discontinuity (Lab). Convex creases are not
   edges: they join the faces of one object.
4. **Merging** on the region adjacency graph, most similar pair first. A boundary is a cut
   when it is mostly a depth jump, a concave crease, or an occluding step at the scale of a
   few pixels (real sensors smooth depth edges into ramps). Across other boundaries regions
   merge when their shading-invariant colours are alike or, geometry first, whatever their
   colours when their union completes a compact silhouette at least as convex as its parts
   (print, labels, a box's faces; two objects side by side leave a notch). Across a concave
   crease (not a jump) they merge when the colours are nearly equal (a joint of one object) or
   the one is a small part of the other of a similar colour (a cap, a handle); across an
   occluding step when the region behind is of the front one's colour and the two make one
   convex silhouette (the inside of a bowl seen over its rim). Fragments (texture, slivers)
   join an enclosing or same-coloured neighbour first.
5. **Bridging**: pieces of one object that a nearer object cuts apart (a fork across a box)
   are joined when their colours are alike, what lies between them is in front of them rather
   than visible table, and their facing ends are close in 3D.
   Regions cut by the image's edge that barely rise above the table, reach the height limit
   (a wall, a person) or leave the table's extent (a gripper over its edge) are background.
6. **Completion of the masks**: pixels without depth (dropout at edges, dark or shiny spots) and
   the object's lowest millimetres, which the height threshold leaves on the table, join the
   nearest object when their colour is closer to that object's than to the table's.

Each object gets a confidence, a basic colour name and a rough shape name. The analysis is
cached per frame and parameters, so the enumerator and the segmenter of one run share it.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from scenecomplete.backends.classical.tabletop.bridge import bridge_occlusions
from scenecomplete.backends.classical.tabletop.complete import complete_masks
from scenecomplete.backends.classical.tabletop.cues import (
    colour_edges,
    concave_edges,
    denoised_depth,
    depth_edges,
    fill_nearest,
    label_components,
    surface_normals,
)
from scenecomplete.backends.classical.tabletop.describe import describe_objects
from scenecomplete.backends.classical.tabletop.keep import drop_weak_regions
from scenecomplete.backends.classical.tabletop.merge import merge_regions
from scenecomplete.backends.classical.tabletop.params import TabletopParams
from scenecomplete.backends.classical.tabletop.result import TabletopAnalysis
from scenecomplete.backends.classical.tabletop.support import find_table, foreground_on_table
from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.geometry.plane import signed_distance
from scenecomplete.model import RGBDFrame


def analyze_tabletop(
    frame: RGBDFrame, params: TabletopParams | None = None, *, trace: dict[str, np.ndarray] | None = None
) -> TabletopAnalysis:
    """Find the table plane and the objects on it (uncached; see :func:`cached_tabletop_analysis`).

    A frame larger than ``analysis_max_size`` on its long side is analysed subsampled by an
    integer stride and its masks are scaled back up: the edge, normal and merge scales are
    tuned in pixels of a VGA frame, and at 1280x720 the per-pixel normals are too noisy for
    the flatness test while the analysis costs four times as much.

    ``trace``, when given, is filled with the intermediate images (cropped to the objects'
    box, at the analysed size) for inspection: edge maps, the over-segmentation and the
    merged labels.
    """
    params = params or TabletopParams()
    stride = -(-max(frame.shape) // params.analysis_max_size)
    if stride <= 1:
        return _analyze(frame, params, trace)
    analysis = _analyze(subsample_frame(frame, stride), params, trace)
    height_px, width_px = frame.shape
    objects = [
        replace(
            obj,
            mask=cv2.resize(obj.mask.astype(np.uint8), (width_px, height_px), interpolation=cv2.INTER_NEAREST)
            .astype(bool),
        )
        for obj in analysis.objects
    ]
    return TabletopAnalysis(
        table_plane=analysis.table_plane,
        objects=objects,
        message=f"{analysis.message} (analysed at 1/{stride} resolution)",
    )


def subsample_frame(frame: RGBDFrame, stride: int) -> RGBDFrame:
    """``frame`` at every ``stride``-th pixel: depth sampled (never averaged across an edge),
    colour area-averaged, intrinsics scaled so that each kept pixel sees the same ray."""
    depth = np.ascontiguousarray(frame.depth[stride // 2 :: stride, stride // 2 :: stride])
    height_px, width_px = depth.shape
    rgb = cv2.resize(frame.rgb, (width_px, height_px), interpolation=cv2.INTER_AREA)
    k = frame.intrinsics
    offset = stride // 2  # kept pixel j is pixel stride * j + offset of the original
    intrinsics = k.model_copy(
        update=dict(
            fx=k.fx / stride,
            fy=k.fy / stride,
            cx=(k.cx - offset) / stride,
            cy=(k.cy - offset) / stride,
            width=width_px,
            height=height_px,
        )
    )
    return RGBDFrame(scene_id=frame.scene_id, rgb=rgb, depth=depth, intrinsics=intrinsics, source=frame.source)


def _points_in_workspace(frame: RGBDFrame, params: TabletopParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H, W)`` bool valid pixels, ``(H, W)`` float32 denoised depth (0 where invalid) and
    ``(H, W, 3)`` camera-frame points, with what lies outside ``workspace_box`` invalid."""
    valid = frame.valid_depth
    depth = denoised_depth(frame.depth, valid)
    points = pixel_rays(frame.intrinsics).astype(np.float32) * depth[..., None]
    if params.workspace_box is not None:
        # Outside the user's workspace is background: the table is not searched there either.
        low, high = np.asarray(params.workspace_box[0::2]), np.asarray(params.workspace_box[1::2])
        valid = valid & np.all((points >= low) & (points <= high), axis=-1)
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        points = np.where(valid[..., None], points, 0.0).astype(np.float32)
    return valid, depth, points


def _around(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """The crop of ``mask``'s (``(H, W)`` bool, not empty) bounding box grown by ``margin``
    pixels, within the image."""
    rows, cols = np.nonzero(mask)
    return (
        slice(max(0, rows.min() - margin), min(mask.shape[0], rows.max() + margin + 1)),
        slice(max(0, cols.min() - margin), min(mask.shape[1], cols.max() + margin + 1)),
    )


def _over_segment(
    colour_edge: np.ndarray,
    depth: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    foreground: np.ndarray,
    params: TabletopParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The foreground cut along depth jumps, concave creases and the ``(H, W)`` bool
    ``colour_edge``: ``(H, W)`` int32 region labels, then the ``(H, W, 3)`` normals and the
    ``(H, W)`` bool jump and concave maps they were cut along."""
    # Normals from the objects' points only: the table must not bend a thin object's normals.
    normals, smoothed = surface_normals(points, foreground, params.normal_radius)
    jump = depth_edges(depth, valid, params)
    concave = concave_edges(normals, smoothed, params)
    # Normals mix both sides of a depth jump; a crease found there is an artefact.
    near_jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * params.normal_radius + 3,) * 2, np.uint8)).astype(bool)
    concave &= ~near_jump
    edges = foreground & (jump | concave | colour_edge)
    labels = label_components(foreground & ~edges, min_pixels=12)
    labels = fill_nearest(labels, foreground, max_distance=2 * params.normal_radius + 3)
    return labels, normals, jump, concave


def _table_and_foreground(
    frame: RGBDFrame,
    valid: np.ndarray,
    depth: np.ndarray,
    points: np.ndarray,
    rgb_blur: np.ndarray,
    colour_edge: np.ndarray,
    params: TabletopParams,
) -> tuple[np.ndarray | None, str, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The table plane (or None) with its note, each pixel's height above it (None without
    one), and the ``(H, W)`` bool layers of :func:`foreground_on_table` (without a table: all
    valid pixels are foreground and within the table, none are table or unlike it)."""
    # The table check needs normals of every surface; at half resolution they are cheap enough.
    coarse_valid = valid[::2, ::2]
    coarse_normals, _ = surface_normals(points[::2, ::2], coarse_valid, max(1, params.normal_radius // 2))
    pixel_area = np.square(depth[valid]) / (frame.intrinsics.fx * frame.intrinsics.fy)
    plane, plane_note = find_table(
        points[valid], points[::2, ::2][coarse_valid], coarse_normals[coarse_valid], pixel_area, params
    )
    if plane is not None:
        height = signed_distance(points.reshape(-1, 3), plane).reshape(depth.shape).astype(np.float32)
        height[~valid] = 0.0
        foreground, table_pixels, unlike_table, within_table = foreground_on_table(
            points, height, valid, coarse_normals, colour_edge, rgb_blur, plane, params
        )
    else:
        height = None
        foreground = within_table = valid.copy()
        table_pixels = unlike_table = np.zeros_like(valid)
    # Specks far from everything would only widen the crop below; they are noise.
    foreground = label_components(foreground, min_pixels=12, connectivity=8) > 0
    return plane, plane_note, height, foreground, table_pixels, unlike_table, within_table


def _analyze(frame: RGBDFrame, params: TabletopParams, trace: dict[str, np.ndarray] | None) -> TabletopAnalysis:
    """:func:`analyze_tabletop` at the frame's own resolution."""
    height_px, width_px = frame.shape
    image_area = height_px * width_px
    valid, depth, points = _points_in_workspace(frame, params)
    if params.workspace_box is not None and not valid.any():
        return TabletopAnalysis(table_plane=None, objects=[], message="no depth inside the workspace box")

    # Colour statistics on a 5x5 blur (noise); colour edges on a 3x3 one (sharper).
    rgb_blur = cv2.GaussianBlur(frame.rgb, (5, 5), 0)
    lab_sharp = cv2.cvtColor(cv2.GaussianBlur(frame.rgb, (3, 3), 0).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    colour_edge = colour_edges(lab_sharp, params.colour_edge)
    plane, plane_note, height, foreground, table_pixels, unlike_table, within_table = _table_and_foreground(
        frame, valid, depth, points, rgb_blur, colour_edge, params
    )

    nothing = f"{plane_note}; nothing stands on the table" if plane is not None else f"{plane_note}; no object found"
    if not foreground.any():
        return TabletopAnalysis(table_plane=plane, objects=[], message=nothing)

    # Everything from here on looks only at the objects and a margin of table around them.
    crop = _around(foreground, 4 * params.fill_radius + 2 * params.normal_radius + 4)
    valid, depth, points = valid[crop], depth[crop], points[crop]
    foreground, table_pixels, unlike_table, within_table = (
        foreground[crop],
        table_pixels[crop],
        unlike_table[crop],
        within_table[crop],
    )
    height = height[crop] if height is not None else None
    rgb_blur = rgb_blur[crop]
    colour_edge = colour_edge[crop]
    regions, normals, jump, concave = _over_segment(colour_edge, depth, points, valid, foreground, params)
    labels = regions
    labels = merge_regions(
        labels,
        depth=depth,
        height=height,
        jump=jump,
        concave=concave,
        rgb=rgb_blur,
        fragment_pixels=max(1, int(params.fragment_fraction * image_area)),
        params=params,
    )
    min_pixels = max(1, int(params.min_object_fraction * image_area))
    merged = labels
    gap_px = round(params.bridge_gap_fraction * max(height_px, width_px))
    labels = bridge_occlusions(labels, points, valid, unlike_table, rgb_blur, frame.intrinsics.fx, gap_px, params)
    if trace is not None:
        crop_box = np.array([[crop[0].start, crop[0].stop], [crop[1].start, crop[1].stop]])
        trace.update(crop=crop_box, jump=jump, concave=concave, colour_edge=colour_edge, foreground=foreground)
        trace.update(regions=regions, merged=merged, bridged=labels, within_table=within_table)
        if height is not None:
            trace["height"] = height
    image_edge = np.ones(frame.shape, bool)
    image_edge[3:-3, 3:-3] = False
    labels = drop_weak_regions(
        labels, height, unlike_table, within_table, image_edge[crop], params, min_pixels=min_pixels
    )
    if labels.max() == 0:
        return TabletopAnalysis(table_plane=plane, objects=[], message=nothing)

    core = labels  # masks before completion: only pixels with depth, for 3D statistics
    labels = complete_masks(labels, valid, table_pixels, rgb_blur, params)
    objects = describe_objects(
        labels, core, points, normals, rgb_blur, plane, jump | concave, min_pixels, params, crop, frame.shape
    )
    objects.sort(key=lambda obj: -obj.score)
    return TabletopAnalysis(table_plane=plane, objects=objects, message=f"{plane_note}; {len(objects)} object(s) found")
