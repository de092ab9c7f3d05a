"""Classical amodal completion: extend the visible mask behind its occluders, fill the colour.

The input is the paper's (:func:`scenecomplete.stages.shared.inpainting_input`): the object alone
on white in an enlarged box, and where it may be hidden. That "may be hidden" region is
narrowed by depth order: only the other objects *in front of* this one can hide it (an object
behind it cannot), plus pixels without a depth measurement next to it (a stereo camera's edge
dropouts and shadows). The silhouette is completed into that region only, so a completion
never claims pixels where the camera saw the object's surroundings.

Seeds give different plausible completions; seed 0 is the most conservative:

- seed 0: the visible mask's convex hull (a convex object hidden by a thin occluder),
- seed 1: the hull of the mask and its reflection about its principal axis most perpendicular
  to the occluder (a symmetric object half hidden),
- seed >= 2: a growth into the occluders by a seed-drawn extent (up to about half the object's
  size), followed by the hull.

The colour of the completed pixels is filled by ``cv2.inpaint`` (Telea's method for even seeds,
Navier-Stokes for odd), from the object's own pixels only.
"""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np
from pydantic import Field
from scipy import ndimage

from scenecomplete.stages.contracts import AmodalView, SceneContext
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import inpainting_input


class ClassicalInpaintConfig(BackendConfig):
    """Amodal mask completion by convex, symmetric and growth priors; colour by cv2.inpaint."""

    stage: ClassVar[str] = "inpaint"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "1"

    margin: float = Field(default=0.2, ge=0, le=2, description="Box enlargement per side, fraction of the box size.")
    front_tolerance: float = Field(
        default=0.01, ge=0, description="Metres another object must be nearer, along the contact, to occlude."
    )
    contact_px: int = Field(default=4, ge=1, description="Width of the band where two masks count as touching, pixels.")
    max_growth: float = Field(
        default=0.5, gt=0, description="Largest seed-drawn growth into occluders, fraction of the object's size."
    )
    inpaint_radius: int = Field(default=3, ge=1, description="Neighbourhood radius of cv2.inpaint, pixels.")

    def build(self) -> ClassicalInpainter:
        return ClassicalInpainter(self)


def _dilate(mask: np.ndarray, radius: int, iterations: int = 1) -> np.ndarray:
    """Square dilation by ``radius`` pixels, ``iterations`` times (OpenCV: many times faster than
    ``scipy.ndimage`` on masks of this size)."""
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel, iterations=iterations).astype(bool)


def occluder_masks(
    depth: np.ndarray, masks: np.ndarray, object_index: int, *, front_tolerance: float = 0.01, contact_px: int = 4
) -> np.ndarray:
    """``(H, W)`` bool union of the other objects that are in front of the object.

    Another object occludes this one when their masks touch (within ``contact_px``) and, along
    the contact, its median depth is more than ``front_tolerance`` metres smaller than this
    object's. Depth 0 or NaN counts as unknown.
    """
    own = masks[object_index].astype(bool)
    result = np.zeros_like(own)
    ys, xs = np.nonzero(own)
    if len(ys) == 0:
        return result
    # Contacts lie within contact_px of the object: the rest of the image is never looked at.
    reach = 2 * contact_px + 1
    y0, y1 = max(0, ys.min() - reach), min(own.shape[0], ys.max() + reach + 1)
    x0, x1 = max(0, xs.min() - reach), min(own.shape[1], xs.max() + reach + 1)
    crop_depth = depth[y0:y1, x0:x1]
    valid = np.isfinite(crop_depth) & (crop_depth > 0)
    own_crop = own[y0:y1, x0:x1]
    near_own = _dilate(own_crop, contact_px)
    for j, other in enumerate(masks):
        if j == object_index:
            continue
        other_crop = other[y0:y1, x0:x1].astype(bool)
        their_band = other_crop & near_own & valid
        if not their_band.any():
            continue
        our_band = own_crop & _dilate(other_crop, contact_px) & valid
        if not our_band.any():
            continue
        if np.median(crop_depth[their_band]) < np.median(crop_depth[our_band]) - front_tolerance:
            result |= other.astype(bool)
    return result


def _convex_hull_mask(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if len(xs) < 3:
        return mask.copy()
    hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
    out = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool) | mask


def _reflect(mask: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """The mask reflected about the principal axis (through its centroid) whose normal points
    most nearly along ``towards`` (a 2D direction ``(x, y)``)."""
    ys, xs = np.nonzero(mask)
    centre = np.array([xs.mean(), ys.mean()])
    coords = np.stack([xs, ys], axis=1) - centre
    _, _, axes = np.linalg.svd(coords, full_matrices=False)
    normal = axes[int(np.argmax(np.abs(axes @ towards)))]
    reflected = coords - 2.0 * (coords @ normal)[:, None] * normal + centre
    out = np.zeros_like(mask)
    r = np.round(reflected).astype(int)
    inside = (r[:, 0] >= 0) & (r[:, 0] < mask.shape[1]) & (r[:, 1] >= 0) & (r[:, 1] < mask.shape[0])
    out[r[inside, 1], r[inside, 0]] = True
    return cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)


def complete_mask(own: np.ndarray, hidden: np.ndarray, seed: int, *, max_growth: float = 0.5) -> np.ndarray:
    """``(h, w)`` bool amodal mask: ``own`` (visible) completed into ``hidden`` (may-be-hidden).

    See the module docstring for what each seed does. The result always contains ``own`` and
    adds only pixels of ``hidden``.
    """
    allowed = own | hidden
    if not hidden.any() or not own.any():
        return own.copy()
    if seed == 0:
        grown = _convex_hull_mask(own)
    elif seed == 1:
        ys, xs = np.nonzero(hidden)
        oy, ox = np.nonzero(own)
        towards = np.array([xs.mean() - ox.mean(), ys.mean() - oy.mean()])
        if np.linalg.norm(towards) < 1e-6:
            towards = np.array([1.0, 0.0])
        grown = _convex_hull_mask(own | (_reflect(own, towards) & allowed))
    else:
        rng = np.random.default_rng(seed)
        ys, xs = np.nonzero(own)
        size = max(np.ptp(xs), np.ptp(ys)) + 1
        steps = max(1, round(float(rng.uniform(0.1, max_growth)) * size))
        # Geodesic growth: only through hidden pixels, so it follows the occluder's shape.
        grown = own.copy()
        for _ in range(steps):
            step = _dilate(grown, 1) & allowed
            if np.array_equal(step, grown):
                break
            grown = step
        grown = _convex_hull_mask(grown)
    completed = own | (grown & hidden)
    # Only the part connected to the object counts; a hull corner can poke into a far occluder.
    labels, _ = ndimage.label(completed)
    keep = np.unique(labels[own])
    return np.isin(labels, keep[keep > 0])


def _dilate_cross(mask: np.ndarray, iterations: int) -> np.ndarray:
    """Dilation by the 4-connected cross ``iterations`` times (a diamond of that radius)."""
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.dilate(mask.astype(np.uint8), cross, iterations=iterations).astype(bool)


class ClassicalInpainter:
    """The :class:`~scenecomplete.stages.contracts.Inpainter` of the classical profile."""

    def __init__(self, config: ClassicalInpaintConfig) -> None:
        self.config = config

    def inpaint(self, context: SceneContext, object_index: int, seed: int) -> AmodalView:
        """Amodal mask (full frame), object-on-white image (full frame) and the crop box."""
        frame = context.frame
        masks = np.asarray(context.masks, dtype=bool)
        given = inpainting_input(frame.rgb, masks, object_index, margin=self.config.margin)
        x0, y0, x1, y1 = given.crop
        in_front = occluder_masks(
            frame.depth,
            masks,
            object_index,
            front_tolerance=self.config.front_tolerance,
            contact_px=self.config.contact_px,
        )[y0:y1, x0:x1]
        no_depth = ~(np.isfinite(frame.depth) & (frame.depth > 0))[y0:y1, x0:x1]
        unclaimed = ~np.any(masks, axis=0)[y0:y1, x0:x1]
        # Missing depth next to the object may be the object itself (its edge dropouts).
        dropouts = no_depth & unclaimed & _dilate_cross(given.object_mask, self.config.contact_px)
        hidden = (given.inpaint_mask & in_front) | dropouts
        crop_mask = complete_mask(given.object_mask, hidden, seed, max_growth=self.config.max_growth)

        image = given.image.copy()
        to_fill = crop_mask & ~given.object_mask
        if to_fill.any():
            method = cv2.INPAINT_TELEA if seed % 2 == 0 else cv2.INPAINT_NS
            # Inpaint from the object's own pixels: everything else but them is marked unknown.
            unknown = (~given.object_mask).astype(np.uint8)
            filled = cv2.inpaint(image, unknown, self.config.inpaint_radius, method)
            image[to_fill] = filled[to_fill]
        image[~crop_mask] = 255

        height, width = masks.shape[1:]
        mask = np.zeros((height, width), bool)
        mask[y0:y1, x0:x1] = crop_mask
        rgb = np.full((height, width, 3), 255, np.uint8)
        rgb[y0:y1, x0:x1] = image
        return AmodalView(mask=mask, rgb=rgb, crop=given.crop)
