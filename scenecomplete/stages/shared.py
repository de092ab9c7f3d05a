"""The parts of the method the paper defines independently of any model.

Every backend of a stage uses these, so a learned segmenter and the classical one select masks
the same way, and every inpainter sees the same input construction.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from scenecomplete.errors import SceneCompleteError
from scenecomplete.model import CameraIntrinsics
from scenecomplete.stages.contracts import GeneratedShape, GenerationInput, Segment

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------- segment


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two ``(H, W)`` bool masks (0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def select_non_overlapping(
    candidates: Sequence[Segment],
    *,
    duplicate_iou: float = 0.5,
    min_area: int = 50,
    min_score: float = 0.0,
) -> list[Segment]:
    """Greedy, confidence-ordered selection of non-overlapping masks (the paper's rule).

    Candidates are taken best score first. A candidate whose IoU with an already accepted mask
    exceeds ``duplicate_iou`` is a duplicate (the same object found by two prompts) and is
    dropped; otherwise the pixels already claimed are removed from it, and it is kept if at
    least ``min_area`` pixels remain. The result's masks are pairwise disjoint.
    """
    accepted: list[Segment] = []
    claimed: np.ndarray | None = None
    for candidate in sorted(candidates, key=lambda c: -c.score):
        if candidate.score < min_score:
            continue
        mask = candidate.mask.astype(bool)
        if any(mask_iou(mask, kept.mask) > duplicate_iou for kept in accepted):
            continue
        if claimed is not None:
            mask = mask & ~claimed
        if mask.sum() < min_area:
            continue
        accepted.append(Segment(mask=mask, prompt=candidate.prompt, score=candidate.score))
        claimed = mask.copy() if claimed is None else claimed | mask
    return accepted


# ---------------------------------------------------------------------------- inpaint


@dataclass(frozen=True, eq=False)
class InpaintingInput:
    """The paper's inpainter input for one object.

    Attributes:
        image: ``(h, w, 3)`` uint8 crop: the object's own pixels, white elsewhere.
        inpaint_mask: ``(h, w)`` bool crop: where the inpainter may paint — the union of the
            other objects' masks (the places where this object may be hidden), inside the box.
        object_mask: ``(h, w)`` bool crop of the object's visible mask.
        crop: ``(x0, y0, x1, y1)`` of the crop in the full image (exclusive end).
    """

    image: np.ndarray
    inpaint_mask: np.ndarray
    object_mask: np.ndarray
    crop: tuple[int, int, int, int]


def bounding_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of a non-empty mask, exclusive end."""
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        raise ValueError("bounding box of an empty mask")
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def enlarge_box(box: tuple[int, int, int, int], margin: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Grow a box by ``margin`` times its size on every side, clipped to an ``(H, W)`` image."""
    x0, y0, x1, y1 = box
    dx, dy = int(np.ceil((x1 - x0) * margin)), int(np.ceil((y1 - y0) * margin))
    return max(0, x0 - dx), max(0, y0 - dy), min(shape[1], x1 + dx), min(shape[0], y1 + dy)


def inpainting_input(
    rgb: np.ndarray, masks: np.ndarray, object_index: int, *, margin: float = 0.2
) -> InpaintingInput:
    """Build the inpainter input: object alone on white; inpaint mask = other objects' union.

    Args:
        rgb: ``(H, W, 3)`` uint8 image.
        masks: ``(K, H, W)`` bool visible masks of all objects.
        object_index: which object.
        margin: box enlargement, as a fraction of the box size per side.
    """
    own = masks[object_index].astype(bool)
    others = np.any(np.delete(masks, object_index, axis=0), axis=0) if len(masks) > 1 else np.zeros_like(own)
    x0, y0, x1, y1 = enlarge_box(bounding_box(own), margin, own.shape)
    crop_own = own[y0:y1, x0:x1]
    image = np.full((y1 - y0, x1 - x0, 3), 255, np.uint8)
    image[crop_own] = rgb[y0:y1, x0:x1][crop_own]
    return InpaintingInput(
        image=image,
        inpaint_mask=others[y0:y1, x0:x1] & ~crop_own,
        object_mask=crop_own,
        crop=(x0, y0, x1, y1),
    )


# ---------------------------------------------------------------------------- scale


def lift_pixels(pixels: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Lift ``(N, 2)`` pixel coordinates ``(u, v)`` with a depth map to camera-frame points.

    Returns ``(M, 3)`` points and the ``(N,)`` bool mask of pixels that had a valid depth.
    """
    uv = np.round(np.asarray(pixels, dtype=np.float64)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < depth.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < depth.shape[0])
    z = np.zeros(len(uv))
    z[inside] = depth[uv[inside, 1], uv[inside, 0]]
    valid = inside & np.isfinite(z) & (z > 0)
    u, v, zv = uv[valid, 0], uv[valid, 1], z[valid]
    points = np.stack([(u - intrinsics.cx) * zv / intrinsics.fx, (v - intrinsics.cy) * zv / intrinsics.fy, zv], axis=1)
    return points, valid


def scale_from_correspondences(observed: np.ndarray, generated: np.ndarray, *, trim: float = 0.1) -> float:
    """The paper's scale estimate from matched 3D points.

    ``observed`` and ``generated`` are ``(N, 3)`` points lifted from matched pixels of the
    observation and of the mesh render. Each set is centred on its centroid; the scale is the
    ratio of mean distances to the centroid (observed / generated). The ``trim`` fraction of
    pairs with the largest distances in either set is dropped first, as a guard against the
    few wrong matches that would dominate a mean.
    """
    observed = np.asarray(observed, dtype=np.float64)
    generated = np.asarray(generated, dtype=np.float64)
    if observed.shape != generated.shape or observed.ndim != 2 or observed.shape[1] != 3:
        raise ValueError(f"need two (N, 3) arrays of equal shape, got {observed.shape} and {generated.shape}")
    if len(observed) < 3:
        raise ValueError(f"need at least 3 correspondences, got {len(observed)}")
    d_obs = np.linalg.norm(observed - observed.mean(axis=0), axis=1)
    d_gen = np.linalg.norm(generated - generated.mean(axis=0), axis=1)
    if trim > 0 and len(observed) >= 10:
        keep = (d_obs <= np.quantile(d_obs, 1 - trim)) & (d_gen <= np.quantile(d_gen, 1 - trim))
        observed, generated = observed[keep], generated[keep]
        d_obs = np.linalg.norm(observed - observed.mean(axis=0), axis=1)
        d_gen = np.linalg.norm(generated - generated.mean(axis=0), axis=1)
    spread = d_gen.mean()
    if spread <= 0:
        raise ValueError("generated points are all at one location: the scale is undefined")
    return float(d_obs.mean() / spread)


class ScaleEstimationError(SceneCompleteError, RuntimeError):
    """The observation and the render could not be matched well enough to fix a scale."""


@dataclass(frozen=True)
class ScaleEstimate:
    """One scale estimate and how it came about.

    Attributes:
        scale: factor taking the generated mesh to metres.
        matches: number of correspondences used (0 when none were computed).
        reason: why the value is what it is, in words (recorded with the result).
        estimated: False when the value was not measured (a metric shape passed through).
    """

    scale: float
    matches: int
    reason: str
    estimated: bool


Matcher = Callable[[GenerationInput, GeneratedShape], tuple[np.ndarray, np.ndarray]]
"""``(request, shape) -> (observed (M, 3) camera-frame points, generated (M, 3) mesh-frame points)``."""


def estimate_scale(
    request: GenerationInput,
    shape: GeneratedShape,
    match: Matcher,
    *,
    trust_metric: bool,
    min_matches: int,
    trim: float,
    descriptor: str,
) -> ScaleEstimate:
    """The scale policy every scale backend shares; only the matcher differs.

    A metric shape keeps 1.0 when ``trust_metric`` (its scale is known exactly, an estimate can
    only add error). Otherwise the matched points give :func:`scale_from_correspondences`. A
    metric shape whose matching fails keeps 1.0 and says why; a non-metric shape whose matching
    fails raises :class:`ScaleEstimationError`, because any number returned then would be a
    guess. ``descriptor`` names the matches in messages ("DINOv2 patch").
    """
    if shape.metric and trust_metric:
        return ScaleEstimate(1.0, 0, "metric shape passed through (trust_metric)", estimated=False)
    try:
        observed, generated = match(request, shape)
        if len(observed) < min_matches:
            raise ScaleEstimationError(
                f"object {request.object_index}: only {len(observed)} {descriptor} matches between the "
                f"observation and the render (need {min_matches})"
            )
        value = scale_from_correspondences(observed, generated, trim=trim)
    except (ScaleEstimationError, ValueError) as error:
        if shape.metric:
            reason = f"metric shape kept at scale 1.0: estimate failed ({error})"
            log.warning("object %d: %s", request.object_index, reason)
            return ScaleEstimate(1.0, 0, reason, estimated=False)
        if isinstance(error, ScaleEstimationError):
            raise
        raise ScaleEstimationError(f"object {request.object_index}: scale estimate failed: {error}") from error
    return ScaleEstimate(value, len(observed), f"{len(observed)} {descriptor} matches", estimated=True)


# ---------------------------------------------------------------------------- lift


def lift_mask(
    depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *, max_depth_jump: float = 0.03
) -> np.ndarray:
    """An object's partial point cloud: its mask's valid depth pixels lifted to the camera frame.

    Pixels on the mask's rim whose depth differs from the object's median depth by more than
    ``max_depth_jump`` plus the object's own depth spread are dropped: at a depth edge a sensor
    returns "flying pixels" between foreground and background that belong to neither.

    Returns:
        ``(N, 3)`` float64 points, metres.
    """
    import cv2

    from scenecomplete.geometry.camera import backproject

    mask = mask.astype(bool)
    valid = mask & np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros((0, 3))
    interior = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rim = valid & ~interior
    values = depth[valid]
    median = float(np.median(values))
    spread = float(np.quantile(values, 0.95) - np.quantile(values, 0.05))
    flying = rim & (np.abs(depth - median) > spread / 2 + max_depth_jump)
    return backproject(depth, intrinsics, valid & ~flying)
