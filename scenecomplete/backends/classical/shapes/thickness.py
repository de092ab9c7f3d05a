"""How deep an object may reach behind what the camera saw of it: a local thickness prior.

One view leaves a shadow behind every visible surface, and a family that fits a convex solid
(a superquadric, a footprint hull) fills the shadow of every thin part it spans: the ring of a
lid seen standing, the blades and loops of a pair of scissors, the jaws of a clamp. The image
says which parts are thin: a part's *local thickness* in the image (the radius of the largest
disc inside the silhouette that covers the pixel, Hildebrand & Rüegsegger 1997) is, for the
sticks, rods, rims and blades of household objects, also about its extent along the ray.

:func:`ray_reach` turns that into a limit per pixel: behind the seen surface the object reaches
at most ``factor`` times the local thickness (as a diameter, in metres at the seen depth). The
silhouette it is measured on is generous: the object's visible mask, plus the pixels of nearer
objects and of missing depth (where the object may continue hidden), so an occluded object is
not taken for a thin one. The limit is applied only to voxels that no observed point stands
above (:func:`beyond_reach`): below a seen top there is the object's body down to its floor (a
bottle seen from above looks like a disc, and is tall), and that is the support prior's to
judge.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.model import CameraIntrinsics


def local_thickness(region: np.ndarray, *, ratio: float = 1.35, largest: float = 48.0) -> np.ndarray:
    """``(H, W)`` float32 local thickness (a radius, pixels) of a bool region, 0 outside it.

    Each pixel gets the largest radius ``r`` of the radii ``1, ratio, ratio^2, ...`` such that
    a disc of radius ``r`` inside the region covers it (underestimates by at most ``ratio``).
    Pixels whose own distance to the region's edge is at least ``largest`` are ``inf``: they are
    not thin, and dilating by ever larger discs would cost quadratically in the radius.
    """
    region_u8 = region.astype(np.uint8)
    thickness = np.zeros(region.shape, np.float32)
    if not region_u8.any():
        return thickness
    distance = cv2.distanceTransform(region_u8, cv2.DIST_L2, 5)
    radius = 1.0
    top = min(float(distance.max()), largest)
    thickness[region] = 0.5
    while radius <= top:
        core = (distance >= radius).astype(np.uint8)
        size = 2 * int(np.ceil(radius)) + 1
        covered = cv2.dilate(core, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))) > 0
        thickness[covered & region] = radius
        radius *= ratio
    thickness[distance >= largest] = np.inf
    return thickness


def ray_reach(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    masks: np.ndarray,
    object_index: int,
    *,
    factor: float = 2.0,
    nearer_tolerance: float = 0.01,
) -> np.ndarray:
    """``(H, W)`` float32 metres the object may reach behind the seen surface along each
    pixel's ray; ``inf`` outside the object's (generous) silhouette.

    Args:
        depth: ``(H, W)`` metres, 0 or non-finite where invalid.
        intrinsics: the camera.
        masks: ``(K, H, W)`` bool visible masks.
        object_index: the object.
        factor: reach as a multiple of the local thickness taken as a diameter.
        nearer_tolerance: another object's pixel counts as possibly hiding this one when it is
            nearer than this object's far side (95th percentile depth) plus this, metres.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    own = np.asarray(masks[object_index], dtype=bool)
    reach = np.full(depth.shape, np.inf, np.float32)
    if not (own & valid).any():
        return reach
    far = float(np.quantile(depth[own & valid], 0.95)) + nearer_tolerance
    others = np.delete(np.asarray(masks, dtype=bool), object_index, axis=0).any(axis=0) if len(masks) > 1 else None
    region = own.copy()
    if others is not None:
        region |= others & valid & (depth < far)
    region |= ~valid
    # Work in a box around the object: the thickness of the rest of the image does not matter.
    ys, xs = np.nonzero(own)
    span = max(np.ptp(ys), np.ptp(xs)) + 1
    y0, y1 = max(0, ys.min() - span), min(depth.shape[0], ys.max() + span + 1)
    x0, x1 = max(0, xs.min() - span), min(depth.shape[1], xs.max() + span + 1)
    crop = np.zeros((y1 - y0 + 2, x1 - x0 + 2), bool)  # a border of 1: the crop's edge is not a silhouette
    crop[1:-1, 1:-1] = region[y0:y1, x0:x1]
    # Pixels at the crop's (not the image's) edge continue outside: pad them by replication.
    crop[0, 1:-1], crop[-1, 1:-1] = crop[1, 1:-1], crop[-2, 1:-1]
    crop[:, 0], crop[:, -1] = crop[:, 1], crop[:, -2]
    thickness = local_thickness(crop)[1:-1, 1:-1]
    inside = own[y0:y1, x0:x1]
    seen = np.where(valid[y0:y1, x0:x1], depth[y0:y1, x0:x1], np.nan)
    # Metres per pixel at the seen depth (the object's median depth where the pixel has none).
    scale = np.where(np.isfinite(seen), seen, float(np.median(depth[own & valid]))) / intrinsics.fx
    limited = np.where(inside, factor * 2.0 * thickness * scale, np.inf).astype(np.float32)
    reach[y0:y1, x0:x1] = limited
    return reach


def beyond_reach(
    voxel_pixels: np.ndarray,
    voxel_depth: np.ndarray,
    seen_depth: np.ndarray,
    reach: np.ndarray,
    observed: np.ndarray,
) -> np.ndarray:
    """``(nx, ny, nz)`` bool voxels farther behind the seen surface than the reach allows and
    with no observed voxel above them in their column (see the module docstring).

    Args:
        voxel_pixels: ``(nx * ny * nz,)`` flat pixel of each voxel centre, -1 outside the image.
        voxel_depth: ``(nx * ny * nz,)`` camera depth of each voxel centre, metres.
        seen_depth: ``(H, W)`` seen depth, metres, 0 where unknown.
        reach: ``(H, W)`` from :func:`ray_reach`.
        observed: ``(nx, ny, nz)`` bool voxels holding observed points (sets the shape).
    """
    inside = voxel_pixels >= 0
    pixels = voxel_pixels[inside]
    seen = seen_depth.ravel()[pixels]
    limit = reach.ravel()[pixels]
    far = np.zeros(len(voxel_pixels), bool)
    far[inside] = (seen > 0) & np.isfinite(limit) & (voxel_depth[inside] - seen > limit)
    return far.reshape(observed.shape) & ~_below_seen(observed)


def reach_ratio(
    voxel_pixels: np.ndarray,
    voxel_depth: np.ndarray,
    seen_depth: np.ndarray,
    reach: np.ndarray,
    observed: np.ndarray,
) -> np.ndarray:
    """``(nx, ny, nz)`` float32: how far each voxel lies behind the seen surface, in units of
    its pixel's reach (0 where no limit applies); ``ratio > s`` is :func:`beyond_reach` with the
    reach scaled by ``s``, which lets a hypothesis draw how thick the hidden part is."""
    inside = voxel_pixels >= 0
    pixels = voxel_pixels[inside]
    seen = seen_depth.ravel()[pixels]
    limit = reach.ravel()[pixels]
    ratio = np.zeros(len(voxel_pixels), np.float32)
    limited = (seen > 0) & np.isfinite(limit) & (limit > 0)
    behind = np.where(limited, voxel_depth[inside] - seen, 0.0)
    ratio[inside] = np.where(limited, behind / np.where(limited, limit, 1.0), 0.0)
    ratio_grid = ratio.reshape(observed.shape)
    ratio_grid[_below_seen(observed)] = 0.0
    return ratio_grid


def _below_seen(observed: np.ndarray) -> np.ndarray:
    """Voxels with an observed voxel above them: they stand for their column below them (their
    3x3 neighbourhood of columns)."""
    above = np.flip(np.logical_or.accumulate(np.flip(observed, axis=2), axis=2), axis=2)
    return ndimage.binary_dilation(above, np.ones((3, 3, 1), bool))
