"""The support surface: which plane is the table, how far it extends, and which pixels stand
on it (objects) rather than being part of it (its texture, the sensor's smoothed edges).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.merge import colour_distance
from scenecomplete.backends.classical.tabletop.params import TabletopParams, noise_sigma
from scenecomplete.geometry.plane import fit_plane_ransac, plane_basis, signed_distance


@dataclass(frozen=True)
class _PlaneCandidate:
    plane: np.ndarray  # (4,), normal towards the camera
    fraction: float  # of all valid depth pixels within the threshold
    agreeing: float  # of its inliers whose normals agree with it
    area: float  # m^2 its inliers cover


def find_table(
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
    candidates = _plane_candidates(points, check_points, check_normals, pixel_area, params)
    cos_tolerance = np.cos(np.radians(params.plane_normal_tolerance_deg))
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


def _plane_candidates(
    points: np.ndarray,
    check_points: np.ndarray,
    check_normals: np.ndarray,
    pixel_area: np.ndarray,
    params: TabletopParams,
) -> list[_PlaneCandidate]:
    """The planes of :func:`find_table`'s arguments, largest first, each found by RANSAC on
    the points the earlier ones left, with the share of their points whose normals agree
    with them and the area they cover (m^2)."""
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

    return candidates


def foreground_on_table(
    points: np.ndarray,
    height: np.ndarray,
    valid: np.ndarray,
    coarse_normals: np.ndarray,
    colour_edge: np.ndarray,
    rgb_blur: np.ndarray,
    plane: np.ndarray,
    params: TabletopParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which pixels may belong to objects on the table, all ``(H, W)`` bool.

    Args:
        points: ``(H, W, 3)`` camera-frame points; ``height``: ``(H, W)`` metres above the table;
        valid: pixels with depth; coarse_normals: ``(H/2, W/2, 3)`` normals of every surface;
        colour_edge: ``(H, W)`` bool colour edges; rgb_blur: ``(H, W, 3)`` smoothed colour image.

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
    near = cv2.dilate(rising, np.ones((31, 31), np.uint8)) & ~cv2.dilate(rising, np.ones((7, 7), np.uint8))  # type: ignore[operator,misc]  # cv2 types a dilated uint8 image as integer or floating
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
    # Sensors whose depth outlines coincide with the colour outlines have no halo to remove,
    # and a table-coloured part of an object (a plate's slope, a ball's pale side) would go.
    fattened = _depth_fattened(height, unlike_table & valid, valid & ~unlike_table, min_height, params.halo_evidence)
    halo = _depth_halo(
        at_table & table_coloured,
        table_coloured & valid & (height > min_height) & (height < params.halo_height),
        colour_edge,
        params.halo_px if fattened else 0,
    )
    rising = rising & ~halo
    surface = _main_surface((facing_up & like_table[::2, ::2]) | halo[::2, ::2], rising[::2, ::2])
    over_table, within_table = _over_table(points, plane, points[::2, ::2][surface], valid)
    standing = over_table & (height > min_height) & (height < params.max_height) & ~halo
    # Pixels right next to a standing object mix its colour into the table's (blur,
    # antialiasing): they are the object's outline, not a flat object.
    outline = cv2.dilate(standing.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    flat = _open(over_table & at_table & unlike_table & ~outline, ~valid)
    flat = _set_off(flat, at_table & ~unlike_table & ~outline, rgb_blur, params.flat_contrast)
    foreground = _open(standing, ~valid) | flat
    return foreground, at_table & ~flat, unlike_table, within_table


# How far either side of a flat region's outline its contrast with the table is measured.
_OUTLINE_PX = 3


def _set_off(flat: np.ndarray, table: np.ndarray, rgb: np.ndarray, threshold: float) -> np.ndarray:
    """``(H, W)`` bool: the connected parts of ``flat`` whose colour along their outline
    differs from that of the ``table`` pixels just outside it (both ``(H, W)`` bool; 3 pixels
    either side) by more than ``threshold`` (:func:`colour_distance`) in ``rgb``
    (``(H, W, 3)``), and those with no table around them (inside an object).

    The table's colour model is learnt next to what stands on it; a lighting gradient across a
    mat, or its overexposed far end, drifts outside the model with no edge anywhere. A flat
    object (a fork, a lid) has an outline: across it the colour changes.
    """
    labels, count = ndimage.label(flat, structure=np.ones((3, 3), bool))
    if count == 0:
        return flat
    outside, (rows, cols) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    outer = table & (outside <= _OUTLINE_PX)
    inner = flat & (ndimage.distance_transform_edt(flat) <= _OUTLINE_PX)
    pixels = rgb.astype(np.float64)

    def mean_colour(label_of: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        counts = np.bincount(label_of, minlength=count + 1)
        sums = np.stack([np.bincount(label_of, weights=colours[:, c], minlength=count + 1) for c in range(3)], 1)
        return sums / np.maximum(counts, 1)[:, None], counts

    inside_colour, _ = mean_colour(labels[inner], pixels[inner])
    outside_colour, ring = mean_colour(labels[rows[outer], cols[outer]], pixels[outer])
    keep = (ring == 0) | (colour_distance(inside_colour, outside_colour) > threshold)
    keep[0] = False
    return keep[labels]


# The band just outside an object's colour outline, and the ring beyond it that must be the
# table for the object to be measured (a fork on a plate has the plate around it), pixels.
_FATTENED_BAND_PX = (1.5, 4.5)
_FATTENED_TABLE_RING_PX = (8.5, 12.5)
# Objects measured: coloured unlike the table, at least this high (metres), with enough band pixels.
_FATTENED_OBJECT_HEIGHT = 0.02
_FATTENED_MIN_BAND_PIXELS = 20


def _depth_fattened(
    height: np.ndarray, coloured: np.ndarray, others: np.ndarray, min_height: np.ndarray | float, evidence: float
) -> bool:
    """Whether the frame's depth outlines are wider than its colour outlines, as stereo and
    structured-light sensors' are (foreground fattening: the depth of an object's edge spills
    over the pixels beside it).

    Measured beside the objects whose colour the table does not have (``coloured``, ``(H, W)``
    bool) and that stand on the table: over the band 2-4 pixels outside each one, the share
    of the other pixels (``others``) that read above the table (``height`` over ``min_height``),
    less that share 8-12 pixels out. The median over objects must reach ``evidence``. With no
    such object to measure, the depth is taken as fattened, as real sensors' is.
    """
    objects = coloured & (height > _FATTENED_OBJECT_HEIGHT)
    objects = cv2.morphologyEx(objects.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)).astype(bool)
    labels, count = ndimage.label(objects)
    if count == 0:
        return True
    distance, (rows, cols) = ndimage.distance_transform_edt(~objects, return_indices=True)
    nearest = labels[rows, cols]
    raised = others & (height > min_height)

    def raised_share(ring_px: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        ring = others & (distance > ring_px[0]) & (distance <= ring_px[1])
        pixels = np.bincount(nearest[ring], minlength=count + 1)
        above = np.bincount(nearest[ring], weights=raised[ring].astype(np.float64), minlength=count + 1)
        return above / np.maximum(pixels, 1), pixels

    band, band_pixels = raised_share(_FATTENED_BAND_PX)
    beyond, _ = raised_share(_FATTENED_TABLE_RING_PX)
    measured = (band_pixels >= _FATTENED_MIN_BAND_PIXELS) & (beyond < 0.5)
    measured[0] = False
    # What rises beyond the band too (a plate under a fork, a neighbour) is not the sensor's.
    return not measured.any() or float(np.median((band - beyond)[measured])) >= evidence


def _depth_halo(surface: np.ndarray, candidates: np.ndarray, colour_edge: np.ndarray, width: int) -> np.ndarray:
    """``(H, W)`` bool: the ``candidates`` (table-coloured pixels that read a little above the
    table) within ``width`` pixels of the table's ``surface`` and reached from it without
    crossing a ``colour_edge`` (all ``(H, W)`` bool).

    Structured-light and stereo sensors match windows of pixels, so their depth edges are
    smoothed: beside an object, the table reads as a ramp up to the object's height over the
    window's width (the object looks fatter in depth than in colour). In colour those pixels
    are still the table's; taken for the object, they widen it and join neighbouring objects
    along the strips of table between them.
    """
    if width == 0 or not candidates.any():
        return np.zeros_like(candidates)
    size = 2 * width + 1
    near = cv2.dilate(surface.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    # An object whose colour the table's model admits still has a colour edge along its
    # outline; the sensor's ramp does not.
    reach = candidates & near.astype(bool) & ~colour_edge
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
