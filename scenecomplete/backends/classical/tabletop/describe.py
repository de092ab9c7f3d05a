"""Naming the objects: a confidence, a basic colour name and a rough shape name each.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.params import TabletopParams
from scenecomplete.backends.classical.tabletop.result import TabletopObject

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
    radial residual, metres."""
    return _fit_round(points)


def fit_circle(points_2d: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through ``(N, 2)`` points (N >= 3): centre ``(2,)``, radius, RMS."""
    return _fit_round(points_2d)


def _fit_round(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The algebraic fit (``|p|^2 = 2 c . p + k``, linear) of a circle or sphere to ``(N, D)``
    points: centre ``(D,)``, radius and RMS radial residual."""
    dims = points.shape[1]
    design = np.column_stack([2.0 * points, np.ones(len(points))])
    solution, *_ = np.linalg.lstsq(design, (points**2).sum(axis=1), rcond=None)
    centre = solution[:dims]
    radius = float(np.sqrt(max(solution[dims] + centre @ centre, 0.0)))
    residual = np.linalg.norm(points - centre, axis=1) - radius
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
    extent, heights, along = _extents(points, plane)
    dims = np.sort(extent)[::-1]
    if plane is not None and extent[2] < 0.35 * extent[0] and extent[2] < 0.04:
        return "flat object", extent
    if dims[0] > 2.5 * dims[1]:
        return "elongated object", extent
    n = normals[np.linalg.norm(normals, axis=1) > 0.5]
    if len(n) < 20:
        return "object", extent
    if _facing_three_ways(n) > 0.75:
        return "box", extent
    name = _best_primitive(points, plane, extent, heights, along)
    if name is not None:
        return name, extent
    # No primitive fits well (a leaning or partly hidden object): normals that all lie near one
    # great circle (perpendicular to one axis) still say "cylinder".
    side_normals = n if plane is None else n[np.abs(n @ plane[:3]) < np.cos(np.radians(25.0))]
    if len(side_normals) >= 20:
        moments = np.linalg.eigvalsh(side_normals.T @ side_normals / len(side_normals))  # ascending
        if moments[0] < 0.12 * moments[2]:
            return "cylinder", extent
    return "object", extent


def _extents(
    points: np.ndarray, plane: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The ``(3,)`` extents of ``(N, 3)`` points (2nd-98th percentile), with each point's height
    above the table and ``(N, 2)`` footprint coordinates (major axis first) when there is a
    table ``plane``; by 3D PCA, and None for both, without one."""
    if plane is None:
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        lo, hi = np.percentile(centred @ vt.T, [2, 98], axis=0)
        return hi - lo, None, None
    up = plane[:3]
    heights = points @ up + plane[3]
    flat = points - np.outer(points @ up, up)
    centred = flat - flat.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt[:2].T
    lo, hi = np.percentile(along, [2, 98], axis=0)
    footprint = hi - lo
    return np.array([footprint[0], footprint[1], np.percentile(heights, 98)]), heights, along


def _facing_three_ways(normals: np.ndarray) -> float:
    """Share of the ``(M, 3)`` unit normals within 12 degrees of one of three dominant
    directions (greedy modes): a box's faces."""
    cos_tol = np.cos(np.radians(12.0))
    sample = normals[:: max(1, len(normals) // 400)]  # a deterministic subsample keeps this O(N)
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
    return covered / len(sample)


def _best_primitive(
    points: np.ndarray,
    plane: np.ndarray | None,
    extent: np.ndarray,
    heights: np.ndarray | None,
    along: np.ndarray | None,
) -> str | None:
    """"round object" or "cylinder", whichever primitive explains the visible surface best
    relative to its size (a sphere; a standing can's wall as a circle in the footprint; a lying
    cylinder as a circle across the footprint's long axis), or None if none fits well enough."""
    largest = float(np.max(extent))
    fits: dict[str, float] = {}
    _, radius, rms = fit_sphere(points)
    if 0.25 * largest <= radius <= 0.8 * largest:
        fits["round object"] = rms / radius
    if plane is not None and heights is not None and along is not None:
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
    name = min(fits, key=fits.__getitem__) if fits else None
    return name if name is not None and fits[name] < 0.12 else None


def describe_objects(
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
