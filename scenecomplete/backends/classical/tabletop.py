"""Geometric analysis of a tabletop RGB-D frame, shared by the classical enumerate and segment.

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
   (a fork, a lid) that a Gaussian model of the table's colour rejects.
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

import hashlib
import heapq
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import ndimage

from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.geometry.plane import fit_plane_ransac, plane_basis, signed_distance
from scenecomplete.model import RGBDFrame


class TabletopParams(BaseModel):
    """Parameters of the tabletop analysis (plane, edges, merging); all enter artifact keys."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(default=0, description="Seed of the RANSAC plane sampler.")
    plane_threshold: float = Field(
        default=0.008, gt=0, description="RANSAC inlier distance to the table plane, metres."
    )
    ransac_iterations: int = Field(default=300, ge=1, description="Number of RANSAC plane hypotheses.")
    ransac_sample: int = Field(default=4000, ge=3, description="Points subsampled to score RANSAC hypotheses.")
    below_penalty: float = Field(
        default=0.5, ge=0, description="RANSAC score penalty per point behind a plane (prefers the support surface)."
    )
    min_plane_fraction: float = Field(
        default=0.15, ge=0, le=1, description="Fraction of valid depth pixels the table must cover to count as found."
    )
    plane_normal_tolerance_deg: float = Field(
        default=15.0,
        gt=0,
        lt=90,
        description="Table inliers' normals must mostly lie within this angle of the plane's, degrees.",
    )
    table_colour_sigma: float = Field(
        default=5.0,
        gt=0,
        description="Colour distance from the table (in its standard deviations) that marks a flat object.",
    )
    depth_noise: float = Field(
        default=0.0015,
        ge=0,
        description="Depth noise (one sigma) at 1 m, metres; it grows with depth squared (stereo and ToF sensors).",
    )
    support_candidates: int = Field(
        default=4, ge=1, description="Planes searched for the support surface, largest first."
    )
    min_support_fraction: float = Field(
        default=0.04, ge=0, le=1, description="Fraction of valid depth pixels a smaller support candidate must hold."
    )
    min_support_area: float = Field(
        default=0.08, ge=0, description="Area a support surface above the largest plane must cover, square metres."
    )
    min_support_rise: float = Field(
        default=0.25,
        ge=0,
        description="Height a support surface must stand above the largest plane (a table over the floor), metres.",
    )
    workspace_box: tuple[float, float, float, float, float, float] | None = Field(
        default=None,
        description="Camera-frame box (x0, x1, y0, y1, z0, z1), metres, outside which depth is background.",
    )
    analysis_max_size: int = Field(
        default=640, ge=64, description="Larger frames are analysed subsampled to this many pixels on their long side."
    )
    surface_colour_sigma: float = Field(
        default=3.0,
        gt=0,
        description="Colour distance from the table (in its standard deviations) within which a pixel extends its surface.",
    )
    min_height: float = Field(default=0.006, ge=0, description="Height above the table where objects start, metres.")
    max_height: float = Field(default=0.5, gt=0, description="Height above the table where objects end, metres.")
    depth_edge_abs: float = Field(
        default=0.01, gt=0, description="Smallest depth jump across 2 pixels that is an edge, metres."
    )
    depth_edge_rel: float = Field(
        default=0.02, ge=0, description="Depth jump across 2 pixels that is an edge, as a fraction of depth."
    )
    normal_radius: int = Field(
        default=3, ge=1, description="Half-size of the window smoothing points for normals, pixels."
    )
    concave_angle_deg: float = Field(
        default=25.0, gt=0, lt=180, description="Normal angle across a concave crease that is an edge, degrees."
    )
    colour_edge: float = Field(
        default=14.0, gt=0, description="Lab difference across 2 pixels (1.5x across 4) that is a colour edge."
    )
    colour_merge: float = Field(
        default=10.0, gt=0, description="Shading-invariant colour distance below which adjacent regions merge."
    )
    convex_merge_solidity: float = Field(
        default=0.7,
        gt=0,
        description="Union solidity (area over convex hull) at which regions of any colour merge across a smooth boundary.",
    )
    seen_into_colour_merge: float = Field(
        default=20.0, gt=0, description="Colour distance below which a region seen behind another may be its inside."
    )
    seen_into_concavity: float = Field(
        default=0.1, ge=0, le=1, description="Share of concave pixels a region seen behind another needs to be its inside."
    )
    seen_into_solidity: float = Field(
        default=0.8, gt=0, description="Union solidity at which a region seen behind another is its inside (a bowl's)."
    )
    part_fraction: float = Field(
        default=0.15,
        gt=0,
        le=1,
        description="A region this much smaller than its neighbour, joined by a crease, may be its part (a cap).",
    )
    solidity_tolerance: float = Field(
        default=0.02, ge=0, description="How much less convex than its parts a colour-blind merge may be."
    )
    crease_colour_merge: float = Field(
        default=4.0,
        ge=0,
        description="Colour distance below which regions merge across a concave crease (not a depth jump).",
    )
    geometric_boundary: float = Field(
        default=0.4, gt=0, le=1, description="Fraction of depth-jump or concave pixels that makes a boundary a cut."
    )
    jump_boundary: float = Field(
        default=0.5, gt=0, le=1, description="Fraction of depth-jump pixels that keeps even small fragments apart."
    )
    fragment_fraction: float = Field(
        default=0.0015, ge=0, description="Regions smaller than this fraction of the image join a neighbour."
    )
    min_object_fraction: float = Field(
        default=0.0006, ge=0, description="Objects smaller than this fraction of the image are dropped."
    )
    min_object_height: float = Field(
        default=0.012, ge=0, description="Objects must reach this height above the table, metres."
    )
    min_over_table: float = Field(
        default=0.5, ge=0, le=1, description="Fraction of an object that must lie over the table's extent."
    )
    bridge_gap_fraction: float = Field(
        default=0.08,
        ge=0,
        description="Widest occluder that may split one object in two, as a fraction of the image size.",
    )
    fill_radius: int = Field(default=8, ge=0, description="How far masks may grow into pixels without depth, pixels.")
    halo_px: int = Field(
        default=12,
        ge=0,
        description="Width of the band beside the table's surface where table-coloured pixels that read above "
        "it are the table seen through the sensor's smoothed depth edge, pixels at the analysis resolution.",
    )
    halo_height: float = Field(
        default=0.05, ge=0, description="Highest a table-coloured pixel of that band may read, metres."
    )

    @model_validator(mode="after")
    def _heights_ordered(self) -> TabletopParams:
        if self.min_height >= self.max_height:
            raise ValueError(f"min_height ({self.min_height}) must be below max_height ({self.max_height})")
        box = self.workspace_box
        if box is not None and not (box[0] < box[1] and box[2] < box[3] and box[4] < box[5]):
            raise ValueError(f"workspace_box must be (x0, x1, y0, y1, z0, z1) with each low below its high, got {box}")
        return self


@dataclass(frozen=True, eq=False)
class TabletopObject:
    """One object found above the table.

    Attributes:
        mask: ``(H, W)`` bool visible mask (includes colour-completed pixels without depth).
        score: confidence in [0, 1] from boundary strength, size and compactness.
        colour: basic colour name ("red", ..., "grey", "black").
        shape: rough shape name ("box", "cylinder", "round object", "elongated object",
            "flat object", "object").
        extent: ``(3,)`` metres: footprint major, footprint minor, height above the table (a PCA
            extent of the visible points when there is no table).
        rgb: ``(3,)`` mean colour of the object's lit half (its brighter pixels), 0-255.
    """

    mask: np.ndarray
    score: float
    colour: str
    shape: str
    extent: np.ndarray
    rgb: np.ndarray

    @property
    def name(self) -> str:
        """The prompt this object would get from a describer: ``"red box"``."""
        return f"{self.colour} {self.shape}"


@dataclass(frozen=True, eq=False)
class TabletopAnalysis:
    """Result of :func:`analyze_tabletop`.

    Attributes:
        table_plane: ``(4,)`` plane ``n . x + d = 0``, camera frame, normal up (``d > 0``),
            or None when no table was found.
        objects: best score first; masks are pairwise disjoint.
        message: what was found, for logs and the segmentation's message.
    """

    table_plane: np.ndarray | None
    objects: list[TabletopObject]
    message: str


# ------------------------------------------------------------------------------- the analysis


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


def _analyze(frame: RGBDFrame, params: TabletopParams, trace: dict[str, np.ndarray] | None) -> TabletopAnalysis:
    """:func:`analyze_tabletop` at the frame's own resolution."""
    height_px, width_px = frame.shape
    image_area = height_px * width_px
    valid = frame.valid_depth
    depth = _denoised_depth(frame.depth, valid)
    points = pixel_rays(frame.intrinsics).astype(np.float32) * depth[..., None]  # (H, W, 3)
    if params.workspace_box is not None:
        # Outside the user's workspace is background: the table is not searched there either.
        low, high = np.asarray(params.workspace_box[0::2]), np.asarray(params.workspace_box[1::2])
        valid = valid & np.all((points >= low) & (points <= high), axis=-1)
        if not valid.any():
            return TabletopAnalysis(table_plane=None, objects=[], message="no depth inside the workspace box")
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        points = np.where(valid[..., None], points, 0.0).astype(np.float32)

    # The table check needs normals of every surface; at half resolution they are cheap enough.
    coarse_valid = valid[::2, ::2]
    coarse_normals, _ = _normals(points[::2, ::2], coarse_valid, max(1, params.normal_radius // 2))
    pixel_area = np.square(depth[valid]) / (frame.intrinsics.fx * frame.intrinsics.fy)
    plane, plane_note = _find_table(
        points[valid], points[::2, ::2][coarse_valid], coarse_normals[coarse_valid], pixel_area, params
    )
    # Colour statistics on a 5x5 blur (noise); colour edges (below) on a 3x3 one (sharper).
    rgb_blur = cv2.GaussianBlur(frame.rgb, (5, 5), 0)
    if plane is not None:
        height = signed_distance(points.reshape(-1, 3), plane).reshape(depth.shape).astype(np.float32)
        height[~valid] = 0.0
        foreground, table_pixels, unlike_table, within_table = _foreground_on_table(
            points, height, valid, coarse_normals, frame.rgb, rgb_blur, plane, params
        )
    else:
        height = None
        foreground = within_table = valid.copy()
        table_pixels = unlike_table = np.zeros_like(valid)
    # Specks far from everything would only widen the crop below; they are noise.
    foreground = _components(foreground, min_pixels=12, connectivity=8) > 0

    nothing = f"{plane_note}; nothing stands on the table" if plane is not None else f"{plane_note}; no object found"
    if not foreground.any():
        return TabletopAnalysis(table_plane=plane, objects=[], message=nothing)

    # Everything from here on looks only at the objects and a margin of table around them.
    margin = 4 * params.fill_radius + 2 * params.normal_radius + 4
    rows, cols = np.nonzero(foreground)
    crop = (
        slice(max(0, rows.min() - margin), min(height_px, rows.max() + margin + 1)),
        slice(max(0, cols.min() - margin), min(width_px, cols.max() + margin + 1)),
    )
    valid, depth, points = valid[crop], depth[crop], points[crop]
    foreground, table_pixels, unlike_table, within_table = (
        foreground[crop],
        table_pixels[crop],
        unlike_table[crop],
        within_table[crop],
    )
    height = height[crop] if height is not None else None
    # Normals from the objects' points only: the table must not bend a thin object's normals.
    normals, smoothed = _normals(points, foreground, params.normal_radius)

    rgb_blur = rgb_blur[crop]
    jump = _depth_edges(depth, valid, params)
    concave = _concave_edges(normals, smoothed, params)
    # Normals mix both sides of a depth jump; a crease found there is an artefact.
    near_jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * params.normal_radius + 3,) * 2, np.uint8)).astype(bool)
    concave &= ~near_jump
    lab_sharp = cv2.cvtColor(cv2.GaussianBlur(frame.rgb[crop], (3, 3), 0).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    colour_edge = _colour_edges(lab_sharp, params.colour_edge)

    edges = foreground & (jump | concave | colour_edge)
    labels = _components(foreground & ~edges, min_pixels=12)
    labels = _fill_nearest(labels, foreground, max_distance=2 * params.normal_radius + 3)
    regions = labels
    labels = _merge_regions(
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
    if trace is not None:
        trace.update(
            crop=np.array([[crop[0].start, crop[0].stop], [crop[1].start, crop[1].stop]]),
            jump=jump,
            concave=concave,
            colour_edge=colour_edge,
            foreground=foreground,
            regions=regions,
            merged=labels,
        )
    gap_px = round(params.bridge_gap_fraction * max(height_px, width_px))
    labels = _bridge_occlusions(labels, points, valid, unlike_table, rgb_blur, frame.intrinsics.fx, gap_px, params)
    if trace is not None:
        trace.update(bridged=labels, within_table=within_table)
        if height is not None:
            trace["height"] = height
    image_edge = np.ones(frame.shape, bool)
    image_edge[3:-3, 3:-3] = False
    labels = _drop_weak_regions(
        labels, height, unlike_table, within_table, image_edge[crop], params, min_pixels=min_pixels
    )
    if labels.max() == 0:
        return TabletopAnalysis(table_plane=plane, objects=[], message=nothing)

    core = labels  # masks before completion: only pixels with depth, for 3D statistics
    labels = _complete_masks(labels, valid, table_pixels, rgb_blur, params)
    objects = _describe_objects(
        labels, core, points, normals, rgb_blur, plane, jump | concave, min_pixels, params, crop, frame.shape
    )
    objects.sort(key=lambda obj: -obj.score)
    return TabletopAnalysis(table_plane=plane, objects=objects, message=f"{plane_note}; {len(objects)} object(s) found")


# ------------------------------------------------------------------------------- the cache

_CACHE: OrderedDict[str, TabletopAnalysis] = OrderedDict()
_CACHE_LOCK = threading.Lock()
_CACHE_SIZE = 8


def frame_digest(frame: RGBDFrame, params: TabletopParams) -> str:
    """Content key of a frame and the analysis parameters (blake2b of the arrays and JSON)."""
    digest = hashlib.blake2b(digest_size=16)
    for array in (frame.depth, frame.rgb):
        digest.update(str(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    digest.update(frame.intrinsics.model_dump_json().encode())
    digest.update(params.model_dump_json().encode())
    return digest.hexdigest()


def cached_tabletop_analysis(frame: RGBDFrame, params: TabletopParams | None = None) -> TabletopAnalysis:
    """:func:`analyze_tabletop` through a small per-process LRU keyed by content, so that the
    enumerator and the segmenter of one frame analyse it once. Thread-safe; the analysis is
    immutable (its masks are read-only)."""
    params = params or TabletopParams()
    key = frame_digest(frame, params)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    analysis = analyze_tabletop(frame, params)
    for obj in analysis.objects:
        for array in (obj.mask, obj.extent, obj.rgb):
            array.setflags(write=False)
    if analysis.table_plane is not None:
        analysis.table_plane.setflags(write=False)
    with _CACHE_LOCK:
        _CACHE[key] = analysis
        _CACHE.move_to_end(key)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return analysis


def clear_tabletop_cache() -> None:
    """Forget every cached analysis (for tests and memory-bound workers)."""
    with _CACHE_LOCK:
        _CACHE.clear()


# ------------------------------------------------------------------------------- table


def noise_sigma(depth: np.ndarray | float, params: TabletopParams) -> np.ndarray | float:
    """Depth noise (one sigma, metres) at ``depth`` metres: ``depth_noise * z^2``."""
    return params.depth_noise * np.square(depth)


@dataclass(frozen=True)
class _PlaneCandidate:
    plane: np.ndarray  # (4,), normal towards the camera
    fraction: float  # of all valid depth pixels within the threshold
    agreeing: float  # of its inliers whose normals agree with it
    area: float  # m^2 its inliers cover


def _find_table(
    points: np.ndarray,
    check_points: np.ndarray,
    check_normals: np.ndarray,
    pixel_area: np.ndarray,
    params: TabletopParams,
) -> tuple[np.ndarray | None, str]:
    """The support surface of ``(N, 3)`` valid points, or None with the reason; ``(M, 3)``
    ``check_points`` with their ``(M, 3)`` normals test flatness, and ``(N,)`` ``pixel_area``
    is the area each point's pixel covers at unit incidence (``z^2 / (fx fy)``, m^2).

    Planes are found largest first (each search on the points the earlier ones left). A plane
    is a surface when its inliers are locally planar with its orientation: a gently curved
    surface (a large ball filling the view) also has a band of points near some plane, but
    their normals disagree with it. The table is the plane that carries the objects, not
    merely the largest: the largest flat plane holding ``min_plane_fraction`` of the points,
    unless a flat plane parallel to it and ``min_support_rise`` above it (a table standing on
    the floor) covers ``min_support_area``; then the largest such plane (the tops of the
    objects on that table are parallel to it and higher, but smaller).
    """
    if len(points) < 100:
        return None, f"no table plane: only {len(points)} pixels have depth"
    rng = np.random.default_rng(params.seed)
    # The inlier band follows the sensor's noise at the frame's typical depth.
    threshold = max(params.plane_threshold, 4.0 * float(noise_sigma(np.median(points[:, 2]), params)))
    cos_tolerance = np.cos(np.radians(params.plane_normal_tolerance_deg))
    usable_normals = np.linalg.norm(check_normals, axis=1) > 0.5
    candidates: list[_PlaneCandidate] = []
    remaining = np.ones(len(points), bool)
    for attempt in range(params.support_candidates):
        if remaining.sum() < 100:
            break
        fit = fit_plane_ransac(
            points[remaining],
            rng,
            threshold=threshold,
            iterations=params.ransac_iterations,
            sample_size=params.ransac_sample,
            # Behind a table standing on the floor lies the floor: only the first search
            # prefers the surface with nothing behind it.
            below_penalty=params.below_penalty if attempt == 0 else 0.0,
        )
        distance = signed_distance(points, fit.plane)
        inliers = np.abs(distance) < threshold
        fraction = float(inliers.mean())
        if attempt > 0 and fraction < params.min_support_fraction:
            break
        on_plane = (np.abs(signed_distance(check_points, fit.plane)) < threshold) & usable_normals
        agreeing = float(np.mean(check_normals[on_plane] @ fit.plane[:3] > cos_tolerance)) if on_plane.any() else 0.0
        rays = points[inliers] / np.linalg.norm(points[inliers], axis=1, keepdims=True)
        # A pixel seen at a grazing angle covers more of the plane; past 5x it is mostly noise.
        incidence = np.maximum(np.abs(rays @ fit.plane[:3]), 0.2)
        area = float(np.sum(pixel_area[inliers] / incidence))
        candidates.append(_PlaneCandidate(fit.plane, fraction, agreeing, area))
        remaining &= np.abs(distance) >= 2 * threshold

    flat = [c for c in candidates if c.agreeing >= 0.5]
    largest = candidates[0]
    base = largest if flat and flat[0] is largest and largest.fraction >= params.min_plane_fraction else None
    if base is None:
        if largest.fraction < params.min_plane_fraction:
            return None, (
                f"no table plane: the largest plane covers {largest.fraction:.0%} of the depth pixels "
                f"(needs {params.min_plane_fraction:.0%})"
            )
        return None, (
            f"no table plane: the largest plane ({largest.fraction:.0%} of the depth pixels) is not a flat "
            f"surface (only {largest.agreeing:.0%} of its points have normals within "
            f"{params.plane_normal_tolerance_deg:g} degrees)"
        )
    above = [
        c
        for c in flat
        if c is not base
        and c.plane[:3] @ base.plane[:3] > cos_tolerance
        and c.area >= params.min_support_area
        # A table over the floor, not the tops of the objects standing on the larger plane.
        and base.plane[3] - c.plane[3] >= params.min_support_rise
    ]
    if above:
        table = max(above, key=lambda c: c.area)
        rise = base.plane[3] - table.plane[3]
        return table.plane, (
            f"table plane covers {table.fraction:.0%} of the depth pixels ({table.area:.2f} m2, "
            f"{rise:.2f} m above a larger plane)"
        )
    return base.plane, f"table plane covers {base.fraction:.0%} of the depth pixels"


# ------------------------------------------------------------------------------- pixel cues


def _foreground_on_table(
    points: np.ndarray,
    height: np.ndarray,
    valid: np.ndarray,
    coarse_normals: np.ndarray,
    rgb: np.ndarray,
    rgb_blur: np.ndarray,
    plane: np.ndarray,
    params: TabletopParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which pixels may belong to objects on the table, all ``(H, W)`` bool.

    Args:
        points: ``(H, W, 3)`` camera-frame points; ``height``: ``(H, W)`` metres above the table;
        valid: pixels with depth; coarse_normals: ``(H/2, W/2, 3)`` normals of every surface;
        rgb: ``(H, W, 3)`` colour image; rgb_blur: the same smoothed.

    Returns:
        ``foreground`` (standing objects, and flat ones told from the table by colour),
        ``table_pixels`` (the table itself), ``unlike_table`` (colours the table does not
        have) and ``within_table`` (points over the table's extent, shrunk by 1 cm).
    """
    # The height where objects start follows the depth noise: a far table is noisier.
    min_height = np.maximum(params.min_height, 3.0 * noise_sigma(points[..., 2], params))
    at_table = valid & (np.abs(height) <= min_height)
    # The table's colour, where things stand on it (a mat on a bench, a table among others at
    # its height): from the table pixels around what rises above the table. Flat things (a
    # fork, a lid) barely rise above the depth noise; it is their colour that tells them.
    lab = cv2.cvtColor(rgb_blur.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    rising = (valid & (height > min_height) & (height < params.max_height)).astype(np.uint8)
    near = cv2.dilate(rising, np.ones((31, 31), np.uint8)) & ~cv2.dilate(rising, np.ones((7, 7), np.uint8))
    around = at_table & near.astype(bool)
    colour_distance_sq = _table_colour_distance(lab, around if around.sum() >= 500 else at_table)
    # No model of the table's colour (too few table pixels): nothing is told from it by colour.
    unlike_table = valid & np.isfinite(colour_distance_sq) & (colour_distance_sq > params.table_colour_sigma**2)
    like_table = ~np.isfinite(colour_distance_sq) | (colour_distance_sq <= params.surface_colour_sigma**2)
    # Only what stands over the table counts: not the wall or the floor seen beyond it, nor
    # the bench around a mat. The table's extent comes from pixels at its height that face up
    # (a wall meets the table's height along its foot, but faces sideways), have its colour
    # and form the regions that carry things.
    facing_up = at_table[::2, ::2] & (np.einsum("hwc,c->hw", coarse_normals, plane[:3].astype(np.float32)) > 0.85)
    table_coloured = np.isfinite(colour_distance_sq) & (colour_distance_sq <= params.surface_colour_sigma**2)
    halo = _depth_halo(
        at_table & table_coloured,
        table_coloured & valid & (height > min_height) & (height < params.halo_height),
        rgb,
        params,
    )
    rising = rising & ~halo
    surface = _main_surface((facing_up & like_table[::2, ::2]) | halo[::2, ::2], rising[::2, ::2])
    over_table, within_table = _over_table(points, plane, points[::2, ::2][surface], valid)
    standing = over_table & (height > min_height) & (height < params.max_height) & ~halo
    # Pixels right next to a standing object mix its colour into the table's (blur,
    # antialiasing): they are the object's outline, not a flat object.
    outline = cv2.dilate(standing.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    flat = _open(over_table & at_table & unlike_table & ~outline, ~valid)
    foreground = _open(standing, ~valid) | flat
    return foreground, at_table & ~flat, unlike_table, within_table


def _depth_halo(surface: np.ndarray, candidates: np.ndarray, rgb: np.ndarray, params: TabletopParams) -> np.ndarray:
    """``(H, W)`` bool: the ``candidates`` (table-coloured pixels that read a little above the
    table) within ``halo_px`` of the table's ``surface`` (both ``(H, W)`` bool) and reached from
    it without crossing a colour edge of ``rgb`` (``(H, W, 3)``).

    Structured-light and stereo sensors match windows of pixels, so their depth edges are
    smoothed: beside an object, the table reads as a ramp up to the object's height over the
    window's width (the object looks fatter in depth than in colour). In colour those pixels
    are still the table's; taken for the object, they widen it and join neighbouring objects
    along the strips of table between them.
    """
    width = params.halo_px
    if width == 0 or not candidates.any():
        return np.zeros_like(candidates)
    size = 2 * width + 1
    near = cv2.dilate(surface.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    # An object whose colour the table's model admits still has a colour edge along its
    # outline; the sensor's ramp does not.
    lab = cv2.cvtColor(cv2.GaussianBlur(rgb, (3, 3), 0).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    reach = candidates & near.astype(bool) & ~_colour_edges(lab, params.colour_edge)
    _, labels = cv2.connectedComponents((reach | surface).astype(np.uint8), connectivity=4)
    attached = np.zeros(labels.max() + 1, bool)
    attached[np.unique(labels[surface])] = True
    attached[0] = False
    return reach & attached[labels]


def _main_surface(table: np.ndarray, rising: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: the connected regions of the ``(H, W)`` table pixels that carry things.

    Other tables, shelves and benches at the same height (a lab behind the workspace, the
    bench around a mat) lie in the table's plane too, but they are not where the objects
    stand. Kept: the largest region, and the regions at least a tenth its size that touch
    what rises above the table (``rising``, ``(H, W)`` bool) — the strips of table the objects
    cut off from the rest, behind them. Gaps of a few pixels (cables, shadows without depth)
    are closed first.
    """
    closed = cv2.morphologyEx(table.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    if count <= 1:
        return table
    sizes = stats[1:, cv2.CC_STAT_AREA]
    largest = 1 + int(np.argmax(sizes))
    touching = np.zeros(count, bool)
    near = cv2.dilate(rising.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    touching[np.unique(labels[near])] = True
    keep = np.zeros(count, bool)
    keep[1:] = touching[1:] & (sizes >= 0.1 * sizes.max())
    keep[largest] = True
    return table & keep[labels]


def _over_table(
    points: np.ndarray, plane: np.ndarray, table: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels whose point, dropped onto the plane, lands on the table: ``(H, W)`` bool
    within the table grown by 3 cm, and ``(H, W)`` bool within the table shrunk by 1 cm.

    The table's extent is the convex hull of ``(N, 3)`` table points in plane coordinates,
    rasterised at 5 mm. The grown hull admits the pixels that may belong to objects (they
    overhang a little; a partly hidden table edge is rough), so a wall or shelf behind the
    table is not taken for an object; an object must also lie mostly within the shrunk table,
    which drops a wall standing right at the table's edge.
    """
    basis = plane_basis(plane[:3]).astype(np.float32)  # (3, 2)
    if len(table) < 3:
        return valid.copy(), valid.copy()
    table_xy = np.einsum("ni,ij->nj", table[:: max(1, len(table) // 20000)], basis)
    cell, grow = 0.005, 0.03
    low = table_xy.min(axis=0) - grow - cell
    shape = tuple(np.ceil((table_xy.max(axis=0) + grow + cell - low) / cell).astype(int) + 1)
    if shape[0] * shape[1] > 4_000_000:  # a table many metres wide: no limit worth drawing
        return valid.copy(), valid.copy()
    hull = cv2.convexHull(((table_xy - low) / cell).astype(np.int32))
    table_raster = np.zeros((shape[1], shape[0]), np.uint8)
    cv2.fillConvexPoly(table_raster, hull, 1)
    radius = round(grow / cell)
    grown = cv2.dilate(table_raster, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    # 1 cm inside the edge: a wall standing at the edge has its foot on the hull's boundary.
    strict = cv2.erode(table_raster, np.ones((5, 5), np.uint8))
    # einsum, not a BLAS product: with an inner size of 3, BLAS threads only cost time.
    cells = np.floor((np.einsum("ni,ij->nj", points[valid], basis) - low) / cell).astype(np.int64)
    within = (cells[:, 0] >= 0) & (cells[:, 0] < shape[0]) & (cells[:, 1] >= 0) & (cells[:, 1] < shape[1])
    results = []
    for raster in (grown, strict):
        hit = np.zeros(len(cells), bool)
        hit[within] = raster[cells[within, 1], cells[within, 0]] > 0
        inside = np.zeros(valid.shape, bool)
        inside[valid] = hit
        results.append(inside)
    return results[0], results[1]


def _open(mask: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """Morphological opening (3x3) of ``mask`` that treats ``unknown`` pixels (no depth) as
    belonging to it, so dropout next to a thin part does not erase the part too."""
    opened = cv2.morphologyEx((mask | unknown).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return opened.astype(bool) & mask


def _table_colour_distance(lab: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32: each pixel's squared Mahalanobis distance from the table's colour
    (in its standard deviations; infinite where the table has too few pixels to model).

    The table's Lab colour is modelled as one Gaussian around the commonest colour of its
    pixels, re-estimated without the 3-sigma outliers (objects' lowest parts, flat objects).
    Lightness gets extra variance, since shadows and lighting gradients change it more than hue.
    """
    samples = lab[table]
    if len(samples) < 100:
        return np.full(table.shape, np.inf, np.float32)
    samples = samples[:: max(1, len(samples) // 20000)].astype(np.float64)
    extra = np.diag([4.0**2, 2.0**2, 2.0**2])
    # Start from the commonest colour, not the mean: the lowest pixels of flat or dark objects
    # can be a third of the samples, and a model started from all of them admits the objects.
    cell = np.array([5.0, 3.0, 3.0])
    bins, counts = np.unique(np.floor(samples / cell), axis=0, return_counts=True)
    mean = (bins[np.argmax(counts)] + 0.5) * cell
    precision = np.linalg.inv(np.diag(np.square(2.0 * cell)) + extra)
    for _ in range(3):
        centred = samples - mean
        inside = np.einsum("ni,ij,nj->n", centred, precision, centred) < 9.0
        if inside.sum() < 10:  # scattered colours, no mode to refine: keep the wide start
            break
        mean = samples[inside].mean(axis=0)
        precision = np.linalg.inv(np.cov(samples[inside].T) + extra)
    centred = (lab - mean.astype(np.float32)).reshape(-1, 3)
    return np.einsum("ni,ij,nj->n", centred, precision.astype(np.float32), centred).reshape(table.shape)


def _denoised_depth(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 depth after a 5x5 median (speckle and quantisation steps), 0 where
    invalid. The median is used only where it stays close to the raw value: next to holes it
    is pulled towards the zeros."""
    raw = np.where(valid, depth, 0.0).astype(np.float32)
    median = cv2.medianBlur(raw, 5)
    keep = valid & (median > 0) & (np.abs(median - raw) < 0.01)
    return np.where(keep, median, raw).astype(np.float32)


def _depth_edges(depth: np.ndarray, valid: np.ndarray, params: TabletopParams) -> np.ndarray:
    """``(H, W)`` bool: pixels where the depth jumps across their two neighbours (u or v).

    The threshold grows with depth (noise and the footprint of a pixel grow with it); a jump to
    a pixel without depth is unknown, not an edge.
    """
    edges = np.zeros(depth.shape, bool)
    threshold = np.maximum(params.depth_edge_abs, params.depth_edge_rel * depth)
    for axis in (0, 1):
        ahead = np.roll(depth, -1, axis)
        behind = np.roll(depth, 1, axis)
        both = valid & (ahead > 0) & (behind > 0)
        edges |= both & (np.abs(ahead - behind) > threshold)
        # A jump next to a hole still separates the two sides that do have depth.
        edges |= valid & (ahead > 0) & (np.abs(ahead - depth) > threshold)
        edges |= valid & (behind > 0) & (np.abs(behind - depth) > threshold)
    edges[[0, -1], :] = False
    edges[:, [0, -1]] = False
    return edges


def _normals(points: np.ndarray, weights: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit normals towards the camera from a smoothed point map.

    Points are averaged over a ``(2r+1)^2`` window of the pixels in ``weights`` (normalised box
    filter, so holes and other regions do not pull the average), then the normal is the cross
    product of central differences ``r`` pixels apart.

    Returns:
        ``(H, W, 3)`` float32 normals (zeros where undefined) and the ``(H, W, 3)`` smoothed points.
    """
    size = (2 * radius + 1, 2 * radius + 1)
    w = weights.astype(np.float32)
    count = cv2.boxFilter(w, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    summed = cv2.boxFilter(points * w[..., None], -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    enough = weights & (count >= 0.3 * size[0] * size[1])
    smoothed = np.where(enough[..., None], summed / np.maximum(count, 1.0)[..., None], 0.0).astype(np.float32)

    r = radius
    du = np.zeros_like(smoothed)
    dv = np.zeros_like(smoothed)
    du[:, r:-r] = smoothed[:, 2 * r :] - smoothed[:, : -2 * r]
    dv[r:-r] = smoothed[2 * r :] - smoothed[: -2 * r]
    ok = np.zeros_like(enough)
    ok[r:-r, r:-r] = (
        enough[r:-r, r:-r]
        & enough[r:-r, 2 * r :]
        & enough[r:-r, : -2 * r]
        & enough[2 * r :, r:-r]
        & enough[: -2 * r, r:-r]
    )
    normals = np.cross(du, dv)
    length = np.linalg.norm(normals, axis=-1)
    ok &= length > 1e-12
    normals = np.where(ok[..., None], normals / np.maximum(length, 1e-12)[..., None], 0.0)
    # Orient towards the camera: the camera is at the origin, so n . x < 0.
    flip = np.einsum("hwc,hwc->hw", normals, smoothed) > 0
    normals[flip] *= -1
    return normals.astype(np.float32), smoothed


def _concave_edges(normals: np.ndarray, points: np.ndarray, params: TabletopParams) -> np.ndarray:
    """``(H, W)`` bool: pixels on a concave crease (Stein et al.'s convexity criterion).

    Across a pixel, compare the normals ``k`` pixels before and after it (u, v and both
    diagonals): the crease is concave when ``(n_b - n_a) . (x_b - x_a) < 0`` and the normals
    differ by more than the angle. A convex crease (a box's edge) is not a cut.
    """
    k = params.normal_radius + 1
    cos_limit = np.cos(np.radians(params.concave_angle_deg))
    height, width = normals.shape[:2]
    edges = np.zeros((height, width), bool)
    defined = np.any(normals != 0, axis=-1)
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # a = pixel - k*(dv, du), b = pixel + k*(dv, du), over the interior that has both.
        sv, su = k * dv, k * du
        v0, v1 = k, height - k
        u0, u1 = k, width - k
        centre = (slice(v0, v1), slice(u0, u1))
        a = (slice(v0 - sv, v1 - sv), slice(u0 - su, u1 - su))
        b = (slice(v0 + sv, v1 + sv), slice(u0 + su, u1 + su))
        na, nb = normals[a], normals[b]
        both = defined[a] & defined[b]
        bent = np.einsum("hwc,hwc->hw", na, nb) < cos_limit
        closing = np.einsum("hwc,hwc->hw", nb - na, points[b] - points[a]) < 0
        edges[centre] |= both & bent & closing
    return edges


def _colour_edges(lab: np.ndarray, threshold: float) -> np.ndarray:
    """``(H, W)`` bool: pixels whose neighbours (u or v) differ by more than ``threshold`` in
    Lab (lightness at 0.7 weight: shading changes lightness more than hue).

    Two spans: the neighbours 1 pixel away for sharp edges, and 2 pixels away (against 1.5x the
    threshold) for edges the optics or the blur spread over a few pixels.
    """
    weights = np.array([0.7, 1.0, 1.0], np.float32)
    edges = np.zeros(lab.shape[:2], bool)
    for step, limit in ((1, threshold), (2, 1.5 * threshold)):
        for axis in (0, 1):
            difference = (np.roll(lab, -step, axis) - np.roll(lab, step, axis)) * weights
            edges |= np.einsum("hwc,hwc->hw", difference, difference) > limit**2
    return edges


def _components(mask: np.ndarray, *, min_pixels: int, connectivity: int = 4) -> np.ndarray:
    """``(H, W)`` int32 labels of the connected components of ``mask`` (0 = none); components
    under ``min_pixels`` are left unlabelled (for the nearest-region fill)."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=connectivity)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_pixels
    keep[0] = False
    relabel = np.zeros(count, np.int32)
    relabel[keep] = np.arange(1, keep.sum() + 1, dtype=np.int32)
    return relabel[labels]


def _fill_nearest(labels: np.ndarray, where: np.ndarray, max_distance: float) -> np.ndarray:
    """Give every unlabelled pixel of ``where`` within ``max_distance`` pixels of a labelled one
    the label of its nearest labelled pixel (edge bands are a few pixels wide; a speck further
    away belongs to nothing)."""
    if labels.max() == 0:
        return labels
    holes = where & (labels == 0)
    if not holes.any():
        return labels
    distance, (iv, iu) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    holes &= distance <= max_distance
    filled = labels.copy()
    filled[holes] = labels[iv[holes], iu[holes]]
    return filled


# ------------------------------------------------------------------------------- merging


def colour_distance(rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
    """Distance between ``(..., 3)`` RGB colours (0-255, e.g. region means) that tolerates
    shading: the chromaticity ``rgb / (r + g + b)`` difference (x100) plus a small
    log-intensity term, so a box's lit and shaded faces are close while a black and a white
    object are not. The chromaticity of dark colours is mostly noise, so it is damped by the
    darker colour's intensity. Returns ``(...)``."""
    rgb_a = np.asarray(rgb_a, np.float64)
    rgb_b = np.asarray(rgb_b, np.float64)
    total_a = np.maximum(rgb_a.sum(-1), 1.0)
    total_b = np.maximum(rgb_b.sum(-1), 1.0)
    chroma = 100.0 * np.linalg.norm(rgb_a / total_a[..., None] - rgb_b / total_b[..., None], axis=-1)
    darkness = np.minimum(1.0, np.minimum(total_a, total_b) / 180.0)
    lightness = 8.0 * np.abs(np.log((total_a / 3.0 + 12.0) / (total_b / 3.0 + 12.0)))
    return chroma * darkness + lightness


def _occluding_steps(
    depth: np.ndarray, labels: np.ndarray, axis: int, params: TabletopParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H, W-1)`` (axis 1) or ``(H-1, W)`` (axis 0) bools: whether the boundary between the
    pixel and its next neighbour along ``axis`` is concave at the scale of a few pixels, and
    whether the first or the second side of it lies in front (occludes the other).

    Real sensors smooth a depth edge into a ramp several pixels wide, and the pixel-scale jump
    and crease tests miss it. Here each side's surface, seen ``normal_radius`` and twice that
    many pixels from the boundary (beyond the ramp), is extrapolated across it: where the
    other side lies *nearer* than that extrapolation by more than the depth-jump threshold,
    the boundary is an occlusion or a concave contact, as in the convexity criterion of LCCP
    at a wider support. A convex crease (a box's edge) or print on one surface does not
    trigger it, from either side. Only pairs whose samples all lie in the two regions count.
    """
    k = params.normal_radius
    d = np.moveaxis(depth, axis, -1)
    lab = np.moveaxis(labels, axis, -1)
    n = d.shape[-1]
    out = np.zeros(d.shape[:-1] + (n - 1,), bool)
    first_front, second_front = out.copy(), out.copy()
    if n < 4 * k + 2:
        return np.moveaxis(out, -1, axis), np.moveaxis(first_front, -1, axis), np.moveaxis(second_front, -1, axis)

    def at(offset: int, array: np.ndarray) -> np.ndarray:
        # Samples at u + offset for the boundaries between u and u+1, u in [2k, n-2k-2].
        return array[..., 2 * k + offset : n - 2 * k - 1 + offset]

    # Each side's surface from two samples k and 2k pixels from the boundary: beyond the ramp.
    a_outer, a_inner = at(-2 * k, d), at(-k, d)
    b_inner, b_outer = at(k + 1, d), at(2 * k + 1, d)
    la, lb = at(0, lab), at(1, lab)
    defined = (
        (la > 0) & (lb > 0) & (la != lb)
        & (at(-2 * k, lab) == la) & (at(-k, lab) == la) & (at(k + 1, lab) == lb) & (at(2 * k + 1, lab) == lb)
        & (a_outer > 0) & (a_inner > 0) & (b_inner > 0) & (b_outer > 0)
    )  # fmt: skip
    reach = (2 * k + 1) / k  # from the inner sample of one side to the inner sample of the other
    threshold = np.maximum(params.depth_edge_abs, params.depth_edge_rel * 0.5 * (a_inner + b_inner))
    b_nearer = b_inner < a_inner + reach * (a_inner - a_outer) - threshold
    a_nearer = a_inner < b_inner + reach * (b_inner - b_outer) - threshold
    inner = np.s_[..., 2 * k : n - 2 * k - 1]
    out[inner] = defined & (b_nearer | a_nearer)
    first_front[inner] = defined & a_nearer & ~b_nearer
    second_front[inner] = defined & b_nearer & ~a_nearer
    return np.moveaxis(out, -1, axis), np.moveaxis(first_front, -1, axis), np.moveaxis(second_front, -1, axis)


def _merge_regions(
    labels: np.ndarray,
    *,
    depth: np.ndarray,
    height: np.ndarray | None,
    jump: np.ndarray,
    concave: np.ndarray,
    rgb: np.ndarray,
    fragment_pixels: int,
    params: TabletopParams,
) -> np.ndarray:
    """Merge regions of the adjacency graph (union-find, most similar pair first).

    A boundary is a *cut* when more than ``geometric_boundary`` of its pixel pairs lie on a depth
    jump or a concave crease; regions on either side of a cut stay apart. Across other
    boundaries, regions merge when their colours are alike. A fragment (under
    ``fragment_pixels``) is handled first: it joins a neighbour that encloses it or is of a
    similar colour (tiny ones join across colour edges too), unless the boundary is mostly a
    depth jump.
    """
    count = int(labels.max())
    if count <= 1:
        return labels
    flat = labels.ravel()
    area = np.bincount(flat, minlength=count + 1).astype(np.float64)
    rgb_sum = np.stack(
        [np.bincount(flat, weights=rgb[..., c].ravel().astype(np.float64), minlength=count + 1) for c in range(3)], 1
    )
    # Concave pixels inside each region: the inner surface of a bowl or a cup curves away.
    concave_sum = np.bincount(flat, weights=concave.ravel().astype(np.float64), minlength=count + 1)
    # How high each region reaches above the table (95th percentile: noise), for the rims.
    top = np.full(count + 1, np.nan)
    if height is not None:
        for label, box in enumerate(ndimage.find_objects(labels), start=1):
            if box is not None:
                top[label] = np.percentile(height[box][labels[box] == label], 95)

    # Boundary statistics per adjacent pair: pixel pairs, of which on a jump, of which concave;
    # and each region's whole outline (pairs with any other label, the background included).
    codes, n_jump, n_geometric, n_low_front, n_high_front = [], [], [], [], []
    perimeter = np.zeros(count + 1)
    occluding = {axis: _occluding_steps(depth, labels, axis, params) for axis in (0, 1)}
    for axis, (first, second) in (
        (1, (np.s_[:, :-1], np.s_[:, 1:])),
        (0, (np.s_[:-1, :], np.s_[1:, :])),
    ):
        la, lb = labels[first], labels[second]
        differ = la != lb
        perimeter += np.bincount(la[differ], minlength=count + 1) + np.bincount(lb[differ], minlength=count + 1)
        across = differ & (la > 0) & (lb > 0)
        low, high = np.minimum(la[across], lb[across]), np.maximum(la[across], lb[across])
        codes.append(low.astype(np.int64) * (count + 1) + high)
        jumped = jump[first] | jump[second]
        n_jump.append(jumped[across])
        stepped, first_front, second_front = occluding[axis]
        n_geometric.append((jumped | concave[first] | concave[second] | stepped)[across])
        # Which side is in front: from the few-pixel steps, or from the pixel pair at a jump.
        d_first, d_second = depth[first], depth[second]
        apart = np.maximum(params.depth_edge_abs, params.depth_edge_rel * np.maximum(d_first, d_second))
        seen = (d_first > 0) & (d_second > 0)
        first_front = first_front | (seen & (d_first + apart < d_second))
        second_front = second_front | (seen & (d_second + apart < d_first))
        first_low = la[across] < lb[across]
        n_low_front.append(np.where(first_low, first_front[across], second_front[across]))
        n_high_front.append(np.where(first_low, second_front[across], first_front[across]))
    codes_all = np.concatenate(codes)
    if codes_all.size == 0:
        return labels
    unique, inverse = np.unique(codes_all, return_inverse=True)
    totals = np.bincount(inverse).astype(np.float64)
    jumps = np.bincount(inverse, weights=np.concatenate(n_jump).astype(np.float64))
    geometric = np.bincount(inverse, weights=np.concatenate(n_geometric).astype(np.float64))
    low_front = np.bincount(inverse, weights=np.concatenate(n_low_front).astype(np.float64))
    high_front = np.bincount(inverse, weights=np.concatenate(n_high_front).astype(np.float64))
    # adjacency[a][b] = (pairs, on a jump, geometric, where a is in front, where b is in front)
    adjacency: dict[int, dict[int, np.ndarray]] = {}
    for code, stats in zip(unique.tolist(), np.stack([totals, jumps, geometric, low_front, high_front], axis=1)):
        a, b = divmod(code, count + 1)
        adjacency.setdefault(a, {})[b] = stats
        adjacency.setdefault(b, {})[a] = stats[[0, 1, 2, 4, 3]]

    parent = np.arange(count + 1)
    version = np.zeros(count + 1, np.int64)

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    # Each region's convex hull (pixel coordinates), for the silhouette a merge would make.
    hulls: dict[int, np.ndarray] = {}
    for label, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is not None:
            v, u = np.nonzero(labels[box] == label)
            pixels = np.column_stack([u + box[1].start, v + box[0].start]).astype(np.int32)
            hulls[label] = cv2.convexHull(pixels).reshape(-1, 2)

    def solidity(pixels: float, hull: np.ndarray) -> float:
        # Pixel centres: the hull of a region's pixels is about half its outline short of its area.
        hull_area = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
        return float(pixels / hull_area)

    def union_solidity(a: int, b: int) -> float:
        return solidity(area[a] + area[b], cv2.convexHull(np.concatenate([hulls[a], hulls[b]])))

    def completes(a: int, b: int) -> bool:
        """Whether the union of two regions is a compact silhouette at least as convex as the
        less convex of the two: print on a box fills the box's outline, while two objects side
        by side leave a notch between them that neither had."""
        union = union_solidity(a, b)
        parts = min(solidity(area[a], hulls[a]), solidity(area[b], hulls[b]))
        return union >= params.convex_merge_solidity and union >= parts - params.solidity_tolerance

    def level_rims(a: int, b: int) -> bool:
        """Whether two regions reach the same height, as a container's far rim, seen over its
        near one, does (within 2 cm or a fifth of it); an object standing behind another
        has a top of its own. True without a table to measure from."""
        if np.isnan(top[a]) or np.isnan(top[b]):
            return True
        return abs(top[a] - top[b]) <= max(0.02, 0.2 * max(top[a], top[b]))

    def priority(a: int, b: int) -> float | None:
        """Merge priority of two current regions (lower first), None if they must stay apart."""
        total, jumped, geometric, a_front, b_front = adjacency[a][b]
        jump_fraction = jumped / total
        cut = geometric / total > params.geometric_boundary
        distance = float(colour_distance(rgb_sum[a] / area[a], rgb_sum[b] / area[b]))
        small = a if area[a] <= area[b] else b
        if area[small] < fragment_pixels and jump_fraction <= params.jump_boundary:
            # A fragment joins a neighbour of its colour (a sliver between creases) or, across a
            # boundary with no depth jump at all, one that surrounds it (print on a box, a
            # highlight) or any neighbour when it is tiny. A small region of another colour at a
            # crease or a step is a small object of its own (a fork on a plate).
            seamless = jump_fraction <= 0.1
            enclosed = seamless and total / max(1.0, perimeter[small]) >= 0.6
            tiny = seamless and not cut and area[small] < fragment_pixels / 4
            if enclosed or tiny or distance < 2 * params.colour_merge:
                # Fragments first, smallest and most similar first; the boundary length favours
                # the neighbour that surrounds the fragment.
                return -1e6 + area[small] + distance - total / 10.0
        if not cut and distance < params.colour_merge:
            return distance
        behind = a if b_front > a_front else b
        if (
            cut
            and max(a_front, b_front) > 2 * min(a_front, b_front)
            and distance < params.seen_into_colour_merge
            and concave_sum[behind] >= params.seen_into_concavity * area[behind]
            and union_solidity(a, b) >= params.seen_into_solidity
            and (jump_fraction < 0.5 or level_rims(a, b))
        ):
            # Seen into: the inside of a bowl or a cup lies behind its front wall, across the
            # rim, is of its colour and curves away (concave); together the two make one convex
            # silhouette. An object standing behind another is convex, and where the rim is a
            # depth jump, a container's far rim is as high as its near one, while an object
            # behind has a top of its own.
            return params.colour_merge + distance
        if not cut and completes(a, b):
            # Print, labels and the faces of one box differ in colour but join without a step
            # or a concave crease, and together they complete one compact silhouette; two
            # objects side by side leave a notch between them. After the colour matches.
            return params.colour_merge + distance
        # A concave crease without a depth step between regions of one and the same colour is
        # most often a joint of one object (a drill's handle, a bottle's neck), not two objects;
        # so is a much smaller part of a similar colour there (a cap, a mug's handle).
        if jump_fraction <= 0.2 and distance < params.crease_colour_merge:
            return distance
        if (
            jump_fraction <= 0.2
            and area[small] < params.part_fraction * (area[a] + area[b] - area[small])
            and distance < 2 * params.colour_merge
        ):
            return params.colour_merge + distance
        return None

    heap: list[tuple[float, int, int, int, int]] = []

    def push(a: int, b: int) -> None:
        p = priority(a, b)
        if p is not None:
            heapq.heappush(heap, (p, a, b, int(version[a]), int(version[b])))

    for a, neighbours in adjacency.items():
        for b in neighbours:
            if a < b:
                push(a, b)
    while heap:
        _, a, b, va, vb = heapq.heappop(heap)
        if parent[a] != a or parent[b] != b or version[a] != va or version[b] != vb:
            continue  # stale: one side merged or changed since this entry was pushed
        # Merge b into a: sum statistics, combine boundaries, re-score a's boundaries.
        parent[b] = a
        hulls[a] = cv2.convexHull(np.concatenate([hulls[a], hulls.pop(b)])).reshape(-1, 2)
        area[a] += area[b]
        rgb_sum[a] += rgb_sum[b]
        concave_sum[a] += concave_sum[b]
        top[a] = np.fmax(top[a], top[b])
        perimeter[a] += perimeter[b] - 2 * adjacency[a][b][0]
        version[a] += 1
        for c, stats in adjacency.pop(b).items():
            if c == a:
                continue
            towards_b = adjacency[c].pop(b)
            adjacency[a][c] = adjacency[a][c] + stats if c in adjacency[a] else stats.copy()
            adjacency[c][a] = adjacency[c][a] + towards_b if a in adjacency[c] else towards_b.copy()
        del adjacency[a][b]
        for c in list(adjacency[a]):
            push(a, c)

    roots = np.array([find(i) for i in range(count + 1)])
    _, compact = np.unique(roots, return_inverse=True)
    # Label 0 is its own root and the smallest, so it stays 0.
    return compact.astype(np.int32)[labels]


def _bridge_occlusions(
    labels: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    unlike_table: np.ndarray,
    rgb: np.ndarray,
    focal_px: float,
    gap_px: int,
    params: TabletopParams,
) -> np.ndarray:
    """Join the pieces of an object that a nearer object cuts in two.

    A fork lying across a box leaves two box regions that touch nowhere. Two regions that do
    not touch are one object when their colours are alike, they come within ``gap_px`` of each
    other in the image, what lies on the way between them is another object in front of them
    (or has no depth) rather than visible table, and their ends facing each other are close in
    3D (about the gap seen at their depth, plus 1.5 cm).
    """
    count = int(labels.max())
    if count < 2 or gap_px < 1:
        return labels
    height_px, width_px = labels.shape
    flat = labels.ravel()
    area = np.bincount(flat, minlength=count + 1).astype(np.float64)
    mean_rgb = (
        np.stack(
            [np.bincount(flat, weights=rgb[..., c].ravel().astype(np.float64), minlength=count + 1) for c in range(3)],
            1,
        )
        / np.maximum(area, 1)[:, None]
    )
    boxes = ndimage.find_objects(labels)
    touching = set()
    for first, second in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        la, lb = labels[first], labels[second]
        across = (la != lb) & (la > 0) & (lb > 0)
        touching.update(zip(np.minimum(la[across], lb[across]).tolist(), np.maximum(la[across], lb[across]).tolist()))

    parent = list(range(count + 1))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def distance_to(region: np.ndarray) -> np.ndarray:
        return cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, 5)

    for a in range(1, count + 1):
        for b in range(a + 1, count + 1):
            box_a, box_b = boxes[a - 1], boxes[b - 1]
            if box_a is None or box_b is None or (a, b) in touching or find(a) == find(b):
                continue
            # The window where the two regions and the way between them lie.
            v0, v1 = min(box_a[0].start, box_b[0].start), max(box_a[0].stop, box_b[0].stop)
            u0, u1 = min(box_a[1].start, box_b[1].start), max(box_a[1].stop, box_b[1].stop)
            apart_v = max(box_a[0].start, box_b[0].start) - min(box_a[0].stop, box_b[0].stop)
            apart_u = max(box_a[1].start, box_b[1].start) - min(box_a[1].stop, box_b[1].stop)
            if max(apart_v, apart_u) > gap_px:
                continue
            if colour_distance(mean_rgb[a], mean_rgb[b]) >= params.colour_merge:
                continue
            window = (slice(max(0, v0 - 2), min(height_px, v1 + 2)), slice(max(0, u0 - 2), min(width_px, u1 + 2)))
            local = labels[window]
            in_a, in_b = local == a, local == b
            to_a, to_b = distance_to(in_a), distance_to(in_b)
            nearest = float(to_a[in_b].min())
            if nearest > gap_px:
                continue
            # The way between: pixels on (nearly) shortest paths from one region to the other.
            between = (to_a + to_b <= nearest + max(2.0, 0.25 * nearest)) & ~in_a & ~in_b
            local_valid = valid[window]
            # Table seen between them, by height and by colour: the low inside of a white bowl
            # lies at the table's height too, but it is not of the table's colour.
            seen_table = between & (local == 0) & local_valid & ~unlike_table[window]
            if nearest > 3 and seen_table.sum() > 0.2 * max(1, between.sum()):
                continue  # table shows between them: two objects side by side (a crack of a
                # pixel or two is an edge artefact: mixed pixels, a thin part below the threshold)
            # The ends facing each other, and where each would continue behind the occluder.
            end_a = in_a & local_valid & (to_b <= nearest + gap_px / 2)
            end_b = in_b & local_valid & (to_a <= nearest + gap_px / 2)
            if end_a.sum() < 5 or end_b.sum() < 5:
                continue
            point_a = np.median(points[window][end_a], axis=0)
            point_b = np.median(points[window][end_b], axis=0)
            depth = 0.5 * (point_a[2] + point_b[2])
            if np.linalg.norm(point_a - point_b) > 1.5 * (nearest + gap_px) * depth / focal_px + 0.015:
                continue
            occluder = between & (local > 0) & local_valid
            if occluder.any() and np.median(points[window][occluder][:, 2]) > max(point_a[2], point_b[2]) + 0.005:
                continue  # what lies between is behind them, so it cannot have cut one object in two
            parent[find(b)] = find(a)
    roots = np.array([find(i) for i in range(count + 1)])
    _, compact = np.unique(roots, return_inverse=True)
    return compact.astype(np.int32)[labels]


def _drop_weak_regions(
    labels: np.ndarray,
    height: np.ndarray | None,
    unlike_table: np.ndarray,
    within_table: np.ndarray,
    image_edge: np.ndarray,
    params: TabletopParams,
    *,
    min_pixels: int,
) -> np.ndarray:
    """Relabel 1..K keeping regions with at least ``min_pixels`` that stand over the table
    (``min_over_table`` of them) and rise ``min_object_height`` above it (flat specks of table
    noise do not) or, flat, mostly differ from the table's colour (twice the pixels needed:
    colour alone is weaker evidence). A region touching ``image_edge`` (``(H, W)`` bool, the image's outer pixels)
    is dropped when it barely rises above the table, when it reaches the height limit, or when
    a tenth of it lies beyond the table's extent."""
    count = int(labels.max())
    if count == 0:
        return labels
    area = np.bincount(labels.ravel(), minlength=count + 1)
    keep = area >= max(1, min_pixels)
    keep[0] = False
    if height is not None:
        # How high a region rises, robustly: a speck of depth noise on a dark table has a
        # few high pixels, an object most of its pixels.
        rise = np.zeros(count + 1)
        for label, box in enumerate(ndimage.find_objects(labels), start=1):
            if box is not None and keep[label]:
                rise[label] = np.percentile(height[box][labels[box] == label], 90)
        tall = rise >= params.min_object_height
        coloured = np.bincount(labels.ravel(), weights=unlike_table.ravel().astype(np.float64), minlength=count + 1)
        flat_object = (coloured >= 0.6 * area) & (area >= 2 * min_pixels)
        over = np.bincount(labels.ravel(), weights=within_table.ravel().astype(np.float64), minlength=count + 1)
        beyond = keep & tall & (over < params.min_over_table * area)
        keep &= (tall | flat_object) & (over >= params.min_over_table * area)
        # Cut by the image's edge, a region is often what lies around the workspace: the
        # benches around a mat, a shelf or wall behind the table, a robot's gripper.
        at_edge = np.bincount(labels.ravel(), weights=image_edge.ravel().astype(np.float64), minlength=count + 1) > 0
        for label in np.nonzero(keep & at_edge)[0]:
            standing = height[(labels == label) & (height > params.min_height)]
            top = np.percentile(standing, 95) if standing.size else 0.0
            if top < 2 * params.min_object_height:  # flat: the table's own texture, a bench
                keep[label] = False
            elif (
                top > 0.9 * params.max_height  # goes on above the workspace: a wall, a person
                or over[label] < 0.9 * area[label]  # partly beyond the table's extent
            ):
                keep[label] = False
                beyond[label] = True
        # What the things around the workspace reach over the table (a gripper's fingers over
        # the mat, a shelf's front) is cut from them by their own print or a crease, and stands
        # over the table; it is theirs where the two surfaces meet without a step.
        keep &= ~_touching(labels, height, beyond, keep)
    relabel = np.zeros(count + 1, np.int32)
    relabel[keep] = np.arange(1, keep.sum() + 1, dtype=np.int32)
    return relabel[labels]


def _touching(labels: np.ndarray, height: np.ndarray, sources: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """``(K+1,)`` bool: the ``candidates`` regions that meet a ``sources`` region (both
    ``(K+1,)`` bool over the labels of ``(H, W)`` ``labels``) along a boundary of which at least
    a third, and 5 pixel pairs, joins the two at the same ``height`` (``(H, W)``, metres; within
    1 cm): one surface continuing, not one object in front of another."""
    count = len(sources) - 1
    touching = np.zeros(count + 1, bool)
    if not sources.any() or not candidates.any():
        return touching
    shared = np.zeros((count + 1, count + 1))
    level = np.zeros((count + 1, count + 1))
    for first, second in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        la, lb = labels[first], labels[second]
        across = (la != lb) & (la > 0) & (lb > 0)
        a, b = la[across], lb[across]
        same = np.abs(height[first][across] - height[second][across]) < 0.01
        np.add.at(shared, (a, b), 1.0)
        np.add.at(level, (a, b), same.astype(np.float64))
    shared += shared.T
    level += level.T
    meets = (level >= 5) & (level >= shared / 3.0)
    touching = candidates & meets[:, sources].any(axis=1)
    touching[0] = False
    return touching


# ------------------------------------------------------------------------------- completion


def _complete_masks(
    labels: np.ndarray,
    valid: np.ndarray,
    table_pixels: np.ndarray,
    rgb: np.ndarray,
    params: TabletopParams,
) -> np.ndarray:
    """Grow object labels into pixels without depth and into the object's lowest millimetres.

    Candidates are unlabelled pixels within ``fill_radius`` of an object that have no depth or
    lie at table height. Each takes its nearest object's label when its colour is closer to the
    colour of that object nearby than to the colour of the table nearby (both as local means,
    so a textured object or a lit table still compare like with like).
    """
    radius = params.fill_radius
    if radius == 0:
        return labels
    distance, (iv, iu) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    reachable = (labels == 0) & (distance <= radius)
    candidates = reachable & (~valid | table_pixels)
    if not candidates.any():
        return labels
    rgb = rgb.astype(np.float32)
    window = (4 * radius + 1, 4 * radius + 1)

    def local_mean(where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = where.astype(np.float32)
        n = cv2.boxFilter(w, -1, window, normalize=False, borderType=cv2.BORDER_CONSTANT)
        s = cv2.boxFilter(rgb * w[..., None], -1, window, normalize=False, borderType=cv2.BORDER_CONSTANT)
        return s / np.maximum(n, 1.0)[..., None], n

    object_colour, _ = local_mean(labels > 0)
    # Table colour from table pixels not right at an object (those may be its bottom strip).
    table_colour, table_count = local_mean(table_pixels & ~reachable)
    cv, cu = np.nonzero(candidates)
    nv, nu = iv[cv, cu], iu[cv, cu]  # each candidate's nearest object pixel
    colour = rgb[cv, cu]
    to_object = colour_distance(colour, object_colour[nv, nu])  # that object's colour around there
    to_table = np.where(table_count[cv, cu] > 0, colour_distance(colour, table_colour[cv, cu]), np.inf)
    take = (to_object < to_table) & (to_object < 3 * params.colour_merge)
    grown = labels.copy()
    grown[cv[take], cu[take]] = labels[nv[take], nu[take]]
    # Keep only pixels connected to their object through taken pixels: a lone pixel of object
    # colour across a strip of table stays table.
    connected = _components(grown > 0, min_pixels=1)
    owned = np.zeros(int(connected.max()) + 1, bool)
    owned[np.unique(connected[labels > 0])] = True
    grown[(grown > 0) & ~owned[connected]] = 0
    return grown


# ------------------------------------------------------------------------------- description

_COLOUR_NAMES = ("red", "orange", "yellow", "green", "blue", "purple", "pink", "brown", "white", "grey", "black")


def colour_names_of_pixels(rgb: np.ndarray) -> np.ndarray:
    """``(N,)`` indices into the basic colour names for ``(N, 3)`` uint8 RGB pixels (HSV rules)."""
    hsv = cv2.cvtColor(np.asarray(rgb, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV_FULL).reshape(-1, 3)
    hue = hsv[:, 0].astype(np.float32) * (360.0 / 256.0)
    sat = hsv[:, 1].astype(np.float32) / 255.0
    val = hsv[:, 2].astype(np.float32) / 255.0
    index = np.full(len(hsv), _COLOUR_NAMES.index("grey"))
    chromatic = sat >= 0.25
    by_hue = np.select(
        [hue < 12, hue < 40, hue < 70, hue < 165, hue < 255, hue < 290, hue < 340],
        [0, 1, 2, 3, 4, 5, 6],
        default=0,
    )
    index[chromatic] = by_hue[chromatic]
    # Dark or desaturated orange/red/yellow reads as brown (wood, cardboard, chocolate).
    brownish = chromatic & (hue >= 8) & (hue < 50) & ((val < 0.55) | (sat < 0.45) & (val < 0.8))
    index[brownish] = _COLOUR_NAMES.index("brown")
    # Light, weakly saturated red is pink.
    pinkish = chromatic & ((hue < 12) | (hue >= 340)) & (sat < 0.5) & (val > 0.7)
    index[pinkish] = _COLOUR_NAMES.index("pink")
    index[~chromatic & (val > 0.72)] = _COLOUR_NAMES.index("white")
    index[val < 0.18] = _COLOUR_NAMES.index("black")
    return index


def dominant_colour(rgb_pixels: np.ndarray) -> str:
    """The most frequent basic colour name of ``(N, 3)`` uint8 pixels.

    Shaded pixels are darker versions of lit ones; votes are weighted by brightness so the
    lit faces decide, and near-black pixels win only where they are the large majority.
    """
    pixels = np.asarray(rgb_pixels, np.uint8).reshape(-1, 3)
    if len(pixels) == 0:
        return "grey"
    names = colour_names_of_pixels(pixels)
    weight = 0.2 + pixels.max(axis=1).astype(np.float64) / 255.0
    votes = np.bincount(names, weights=weight, minlength=len(_COLOUR_NAMES))
    return _COLOUR_NAMES[int(np.argmax(votes))]


def lit_colour(rgb_pixels: np.ndarray) -> np.ndarray:
    """``(3,)`` mean of the brighter half of ``(N, 3)`` RGB pixels: the object's colour where
    it is lit, which names compare against (shading only darkens)."""
    pixels = np.asarray(rgb_pixels, np.float64).reshape(-1, 3)
    if len(pixels) == 0:
        return np.zeros(3)
    brightness = pixels.sum(axis=1)
    return pixels[brightness >= np.median(brightness)].mean(axis=0)


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere through ``(N, 3)`` points (N >= 4): centre ``(3,)``, radius and RMS
    radial residual, metres. Algebraic fit (``|p|^2 = 2 c . p + k``), which is linear."""
    design = np.column_stack([2.0 * points, np.ones(len(points))])
    solution, *_ = np.linalg.lstsq(design, (points**2).sum(axis=1), rcond=None)
    centre = solution[:3]
    radius = float(np.sqrt(max(solution[3] + centre @ centre, 0.0)))
    residual = np.linalg.norm(points - centre, axis=1) - radius
    return centre, radius, float(np.sqrt(np.mean(residual**2)))


def fit_circle(points_2d: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through ``(N, 2)`` points (N >= 3): centre ``(2,)``, radius, RMS."""
    design = np.column_stack([2.0 * points_2d, np.ones(len(points_2d))])
    solution, *_ = np.linalg.lstsq(design, (points_2d**2).sum(axis=1), rcond=None)
    centre = solution[:2]
    radius = float(np.sqrt(max(solution[2] + centre @ centre, 0.0)))
    residual = np.linalg.norm(points_2d - centre, axis=1) - radius
    return centre, radius, float(np.sqrt(np.mean(residual**2)))


def shape_name(points: np.ndarray, normals: np.ndarray, plane: np.ndarray | None) -> tuple[str, np.ndarray]:
    """A rough shape name for an object's visible ``(N, 3)`` points and ``(M, 3)`` unit normals
    (of its interior pixels; zero rows are ignored), with the table plane if there is one.

    Extents are measured in the table frame (footprint PCA, height above the table) or by 3D
    PCA without a table. Then: thin and wide is "flat object", one extent 2.5x the others is
    "elongated object", normals mostly in up to three directions is "box"; otherwise the
    visible surface is fitted with a sphere and with cylinders (standing: a circle in the
    footprint; lying: a circle across the footprint's long axis) and the best fit, relative to
    its radius, names it "round object" or "cylinder" if it is good enough. Failing that,
    normals spread over one great circle still mean "cylinder"; else "object".

    Returns:
        The name and the ``(3,)`` extents, metres.
    """
    if len(points) < 20:
        return "object", np.zeros(3)
    if len(points) > 3000:  # a deterministic subsample: the fits do not need every pixel
        points = points[:: len(points) // 3000]
    if plane is not None:
        up = plane[:3]
        heights = points @ up + plane[3]
        flat = points - np.outer(points @ up, up)
        centred = flat - flat.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        along = centred @ vt[:2].T  # (N, 2) footprint coordinates, major axis first
        lo, hi = np.percentile(along, [2, 98], axis=0)
        footprint = hi - lo
        extent = np.array([footprint[0], footprint[1], np.percentile(heights, 98)])
    else:
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        lo, hi = np.percentile(centred @ vt.T, [2, 98], axis=0)
        extent = hi - lo
    dims = np.sort(extent)[::-1]
    if plane is not None and extent[2] < 0.35 * extent[0] and extent[2] < 0.04:
        return "flat object", extent
    if dims[0] > 2.5 * dims[1]:
        return "elongated object", extent
    usable = np.linalg.norm(normals, axis=1) > 0.5
    n = normals[usable]
    if len(n) < 20:
        return "object", extent
    # Share of normals within 12 degrees of one of three dominant directions (greedy modes).
    cos_tol = np.cos(np.radians(12.0))
    sample = n[:: max(1, len(n) // 400)]  # a deterministic subsample keeps this O(N)
    remaining = np.ones(len(sample), bool)
    covered = 0
    for _ in range(3):
        if not remaining.any():
            break
        candidates = sample[remaining]
        close = (candidates @ candidates.T) > cos_tol
        best = int(np.argmax(close.sum(axis=1)))
        members = (sample @ candidates[best]) > cos_tol
        covered += int((members & remaining).sum())
        remaining &= ~members
    if covered / len(sample) > 0.75:
        return "box", extent

    # Curved: which primitive explains the visible surface best, relative to its size.
    largest = float(dims[0])
    fits: dict[str, float] = {}
    _, radius, rms = fit_sphere(points)
    if 0.25 * largest <= radius <= 0.8 * largest:
        fits["round object"] = rms / radius
    if plane is not None:
        # The wall of a standing can, without its top cap (the points at its full height).
        side = heights < extent[2] - max(0.01, 0.1 * extent[2])
        if side.sum() >= 10:
            _, radius, rms = fit_circle(along[side])
            if radius <= 0.8 * max(extent[0], extent[1]) and radius > 0:
                fits["cylinder"] = rms / radius
        across = np.column_stack([along[:, 1], heights])
        _, radius, rms = fit_circle(across)
        if 0 < radius <= 0.8 * max(extent[1], extent[2]) and extent[0] > 1.3 * 2 * radius:
            fits["cylinder"] = min(fits.get("cylinder", np.inf), rms / radius)
    name = min(fits, key=fits.get) if fits else None
    if name is not None and fits[name] < 0.12:
        return name, extent
    # No primitive fits well (a leaning or partly hidden object): normals that all lie near one
    # great circle (perpendicular to one axis) still say "cylinder".
    side_normals = n if plane is None else n[np.abs(n @ plane[:3]) < np.cos(np.radians(25.0))]
    if len(side_normals) >= 20:
        moments = np.linalg.eigvalsh(side_normals.T @ side_normals / len(side_normals))  # ascending
        if moments[0] < 0.12 * moments[2]:
            return "cylinder", extent
    return "object", extent


def _describe_objects(
    labels: np.ndarray,
    core: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    rgb: np.ndarray,
    plane: np.ndarray | None,
    geometric_edges: np.ndarray,
    min_pixels: int,
    params: TabletopParams,
    crop: tuple[slice, slice],
    image_shape: tuple[int, int],
) -> list[TabletopObject]:
    """Name, measure and score each labelled region (labels 1..K of the ``crop`` arrays);
    masks are returned at the full ``image_shape``."""
    objects = []
    pad = 2
    kernel = np.ones((2 * params.normal_radius + 1,) * 2, np.uint8)
    for label, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        # Work in the object's box (plus a ring for the outline tests).
        box = (
            slice(max(0, box[0].start - pad), min(labels.shape[0], box[0].stop + pad)),
            slice(max(0, box[1].start - pad), min(labels.shape[1], box[1].stop + pad)),
        )
        mask = labels[box] == label
        own = core[box] == label
        inner = own & cv2.erode(own.astype(np.uint8), kernel).astype(bool)
        if inner.sum() < 50:
            inner = own  # a thin sliver: its boundary normals are all there is
        shape, extent = shape_name(points[box][own].astype(np.float64), normals[box][inner].astype(np.float64), plane)
        full = np.zeros(image_shape, bool)
        full[crop][box] = mask
        objects.append(
            TabletopObject(
                mask=full,
                score=_confidence(mask, labels[box], geometric_edges[box], min_pixels),
                colour=dominant_colour(rgb[box][mask]),
                shape=shape,
                extent=extent,
                rgb=lit_colour(rgb[box][mask]),
            )
        )
    return objects


def _confidence(mask: np.ndarray, labels: np.ndarray, geometric_edges: np.ndarray, min_pixels: int) -> float:
    """Confidence in [0, 1] of one object mask.

    Mean of three terms: boundary strength (the share of the outline that is backed by the
    table, a depth jump or a concave crease rather than only a colour change), size (small
    regions are more often fragments or noise) and solidity (area over convex hull area: a
    single object is compact, two objects glued together or a fragment often are not).
    """
    area = int(mask.sum())
    outline = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ring = cv2.dilate(outline.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~mask
    other = ring & (labels > 0)
    strong_neighbour = cv2.dilate(geometric_edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    weak = other & ~strong_neighbour
    strength = 1.0 - 0.6 * weak.sum() / max(1, ring.sum())
    size = 1.0 - np.exp(-area / (6.0 * min_pixels))
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull_area = cv2.contourArea(cv2.convexHull(np.concatenate(contours))) if contours else 0.0
    solidity = min(1.0, area / hull_area) if hull_area > 0 else 0.0
    return float(np.clip((strength + size + solidity) / 3.0, 0.0, 1.0))
