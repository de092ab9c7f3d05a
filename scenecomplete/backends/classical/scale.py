"""Classical scale estimation: the paper's dense-correspondence method with a hand-made descriptor.

The paper renders the generated mesh from the generator's default view, matches dense DINO
descriptors between the object's crop and the render, lifts the matches to 3D (frame depth on
one side, rendered depth on the other) and takes the ratio of the two point sets' mean distances
to their centroids (:func:`~scenecomplete.stages.shared.scale_from_correspondences`).

Here the descriptor is built from what survives the gap between a real photograph and a flat
render of an untextured mesh:

- **position in the silhouette**: where a pixel lies relative to the object's outline, in units
  of the outline's size (``sqrt(area)``). The observation and the render are brought into one
  frame by a 2D similarity (scale, shift) fitted to their silhouettes: the amodal mask against
  the render, leaving out the render's pixels that fall behind a nearer object outside the
  amodal mask, so an amodal mask that misses the hidden part does not squeeze the render into
  the visible part. Only visible pixels with depth are matched.
- **surface orientation**: the camera-frame normal computed from a depth map by the same
  operator on both sides (frame depth, rendered depth), so sensor-noise smoothing treats both
  alike. The render is made at the pixel scale of the observation first (its intrinsics are
  zoomed by the silhouette scale), which makes that operator comparable.
- **colour** (only when the mesh carries colours): CIE-Lab chroma ``(a*, b*)``, which a grey
  shading change leaves almost unchanged.

Matches are mutual nearest neighbours in the weighted descriptor space below a distance bound.
Keypoint descriptors were tried and rejected: SIFT with Lowe's ratio test found 0-3 matches per
object between a frame and a flat-coloured render of the object's own mesh.

A metric shape (the classical generator's, built in the camera frame) keeps scale 1.0 by
default (``trust_metric``): its scale is known exactly, and an estimate can only add error.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from scenecomplete.geometry.render import render_mesh
from scenecomplete.model import CameraIntrinsics
from scenecomplete.stages.contracts import GeneratedShape, GenerationInput
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.stages.shared import (
    ScaleEstimate,
    ScaleEstimationError,
    estimate_scale,
    lift_pixels,
)

log = logging.getLogger(__name__)


class ClassicalScaleConfig(BackendConfig):
    """Dense classical-descriptor matching between the object's crop and the mesh render."""

    stage: ClassVar[str] = "scale"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "1"

    max_samples: int = Field(
        default=3000, ge=50, description="Pixels sampled per image for matching (grid subsampling)."
    )
    position_weight: float = Field(
        default=1.0, ge=0.0, description="Weight of the position-in-silhouette feature (unit: silhouette size)."
    )
    normal_weight: float = Field(
        default=0.3, ge=0.0, description="Weight of the surface-normal feature (unit: chord between unit normals)."
    )
    colour_weight: float = Field(
        default=0.15,
        ge=0.0,
        description="Weight of the Lab chroma feature (unit: 100 Lab units); used only when the mesh has colours.",
    )
    normal_window: float = Field(
        default=0.04, gt=0.0, description="Depth-smoothing window for normals, as a fraction of the silhouette size."
    )
    max_descriptor_distance: float = Field(
        default=0.25, gt=0.0, description="Mutual matches farther apart than this in descriptor space are dropped."
    )
    edge_erosion: int = Field(
        default=2, ge=0, description="Pixels peeled off the mask edges before sampling (mixed depth at silhouettes)."
    )
    min_matches: int = Field(default=30, ge=3, description="Fewer matches than this is a failed estimate.")
    trim: float = Field(
        default=0.1, ge=0.0, lt=0.5, description="Fraction of extreme correspondences dropped by the scale estimate."
    )
    alignment_iterations: int = Field(
        default=8, ge=0, description="Occlusion-aware silhouette alignment rounds (0: amodal-mask moments only)."
    )
    max_zoom: float = Field(
        default=8.0,
        gt=1.0,
        description="Largest factor the render's intrinsics may be zoomed by to match the observation's pixel scale.",
    )
    trust_metric: bool = Field(
        default=True,
        description="Return 1.0 for shapes marked metric without estimating (False: estimate them too, as a check).",
    )

    def build(self) -> ClassicalScaler:
        return ClassicalScaler(self)


class ClassicalScaler:
    """The ``scale`` stage's classical backend (see the module docstring)."""

    def __init__(self, config: ClassicalScaleConfig) -> None:
        self.config = config

    def scale(self, request: GenerationInput, shape: GeneratedShape) -> float:
        """Factor that takes the generated mesh to metres (≈1 for a metric generator)."""
        estimate = self.estimate(request, shape)
        log.info("object %d: scale %.4f (%s)", request.object_index, estimate.scale, estimate.reason)
        return estimate.scale

    def estimate(self, request: GenerationInput, shape: GeneratedShape) -> ScaleEstimate:
        """The estimate with its match count and reason.

        A metric shape whose matching fails keeps scale 1.0 (it needs none) and says why; a
        non-metric shape whose matching fails raises :class:`ScaleEstimationError`, because any
        number returned then would be a guess.
        """
        return estimate_scale(
            request,
            shape,
            lambda request, shape: match_observation_to_render(request, shape, self.config),
            trust_metric=self.config.trust_metric,
            min_matches=self.config.min_matches,
            trim=self.config.trim,
            descriptor="dense classical-descriptor",
        )


# ---------------------------------------------------------------------------- matching


@dataclass(frozen=True, eq=False)
class _View:
    """Per-pixel descriptors of one image's samples, and where those pixels lift to in 3D."""

    pixels: np.ndarray  # (N, 2) full-image (u, v) of the samples
    descriptors: np.ndarray  # (N, D) weighted features
    depth: np.ndarray  # (H, W) depth used for lifting
    intrinsics: CameraIntrinsics


def match_observation_to_render(
    request: GenerationInput, shape: GeneratedShape, config: ClassicalScaleConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Matched 3D points: ``(M, 3)`` observed (camera frame) and ``(M, 3)`` generated (mesh frame).

    Raises :class:`ScaleEstimationError` when either side has nothing to match.
    """
    frame = request.context.frame
    visible = request.visible_mask.astype(bool)
    amodal = request.amodal.mask.astype(bool) | visible
    samples = _observed_samples(request, visible, config)
    occluders = _occluders(request, visible)

    camera_from_mesh = shape.view_pose.as_matrix()
    render_intrinsics = shape.view_intrinsics
    rendered = render_mesh(shape.mesh, render_intrinsics, camera_from_mesh)
    if rendered.mask.sum() < 3:
        raise ScaleEstimationError(f"object {request.object_index}: the mesh is not visible from its default view")
    zoom, _ = _align_silhouettes(rendered.mask, visible, occluders, amodal, config.alignment_iterations)
    # Zoom the render so the object covers as many pixels as in the observation: then one
    # pixel-sized depth operator means the same thing on both sides.
    zoom = float(np.clip(zoom, 1.0 / config.max_zoom, config.max_zoom))
    if abs(zoom - 1.0) > 0.05:
        render_intrinsics = shape.view_intrinsics.scaled(zoom)
        rendered = render_mesh(shape.mesh, render_intrinsics, camera_from_mesh)
        if rendered.mask.sum() < 3:
            raise ScaleEstimationError(f"object {request.object_index}: the zoomed render is empty")
    scale_2d, shift_2d = _align_silhouettes(rendered.mask, visible, occluders, amodal, config.alignment_iterations)

    # Positions are expressed in the render's silhouette frame; observed pixels get there
    # through the silhouette alignment.
    ys, xs = np.nonzero(rendered.mask)
    centre = np.array([xs.mean(), ys.mean()])
    size = float(np.sqrt(len(xs)))

    def render_position(pixels: np.ndarray) -> np.ndarray:
        return (pixels - centre) / size

    def observed_position(pixels: np.ndarray) -> np.ndarray:
        return ((pixels - shift_2d) / scale_2d - centre) / size

    has_colour = rendered.has_colour[0] and config.colour_weight > 0
    observed = _describe(
        frame.rgb,
        frame.depth.astype(np.float64),
        frame.intrinsics,
        samples,
        amodal,
        observed_position,
        size * scale_2d,
        has_colour,
        config,
    )
    render_samples = _erode(rendered.mask, config.edge_erosion)
    if render_samples.sum() < config.min_matches:
        render_samples = rendered.mask
    generated = _describe(
        rendered.rgb,
        rendered.depth.astype(np.float64),
        render_intrinsics,
        render_samples,
        rendered.mask,
        render_position,
        size,
        has_colour,
        config,
    )

    obs_index, gen_index = _mutual_nearest(observed.descriptors, generated.descriptors, config.max_descriptor_distance)
    return _lift_pairs(observed, generated, obs_index, gen_index, camera_from_mesh)


def _observed_samples(request: GenerationInput, visible: np.ndarray, config: ClassicalScaleConfig) -> np.ndarray:
    """The visible pixels with valid depth that are described: off the mask's edge, unless a thin
    object would keep too few (then its edge pixels rather than none)."""
    frame = request.context.frame
    samples = _erode(visible, config.edge_erosion) & frame.valid_depth
    if samples.sum() < config.min_matches:
        samples = visible & frame.valid_depth
    if samples.sum() < 3:
        raise ScaleEstimationError(f"object {request.object_index}: no visible pixels with valid depth")
    return samples


def _lift_pairs(
    observed: _View, generated: _View, obs_index: np.ndarray, gen_index: np.ndarray, camera_from_mesh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The matched pixels lifted to 3D: observed in the camera frame, generated in the mesh frame,
    on the pairs whose depth is valid on both sides."""
    observed_points, obs_valid = lift_pixels(observed.pixels[obs_index], observed.depth, observed.intrinsics)
    generated_points, gen_valid = lift_pixels(generated.pixels[gen_index], generated.depth, generated.intrinsics)
    both = obs_valid & gen_valid
    # lift_pixels returns only the valid rows; re-align the two sides on the pairs valid in both.
    observed_points = observed_points[both[obs_valid]]
    generated_points = generated_points[both[gen_valid]]
    mesh_from_camera = np.linalg.inv(camera_from_mesh)
    generated_points = generated_points @ mesh_from_camera[:3, :3].T + mesh_from_camera[:3, 3]
    return observed_points, generated_points


def _occluders(request: GenerationInput, visible: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: pixels where something nearer than the object may hide part of it.

    Those are the other objects' pixels measured nearer than the far side of this object's
    visible surface (its 95th-percentile depth), and the pixels just outside the image (the
    caller treats out-of-image as hidden too).
    """
    context = request.context
    depth = context.frame.depth
    own = depth[visible & context.frame.valid_depth]
    far = float(np.quantile(own, 0.95)) if own.size else np.inf
    others = np.zeros_like(visible)
    for k, mask in enumerate(context.masks):
        if k != request.object_index:
            others |= mask.astype(bool)
    nearer = context.frame.valid_depth & (depth < far)
    return others & nearer


def _align_silhouettes(
    render_mask: np.ndarray, visible: np.ndarray, occluders: np.ndarray, amodal: np.ndarray, iterations: int
) -> tuple[float, np.ndarray]:
    """The 2D similarity ``p = s q + t`` taking render pixels ``q`` onto observed pixels ``p``.

    Starts from the moments of the amodal mask (its area and centroid against the render's),
    then repeatedly matches them with the moments of the render pixels that land in the image
    and not on an occluder outside the amodal mask: when the amodal mask is too small (an
    inpainter that did not complete an occluded object), the render's part hidden behind the
    occluder is left out instead of squeezing the whole render into the visible part.
    """
    ys, xs = np.nonzero(render_mask)
    rendered = np.stack([xs, ys], axis=1).astype(np.float64)
    ay, ax = np.nonzero(amodal)
    target_centre = np.array([ax.mean(), ay.mean()])
    scale = float(np.sqrt(len(ax) / len(rendered)))
    shift = target_centre - scale * rendered.mean(axis=0)
    excused = occluders & ~amodal
    height, width = amodal.shape
    for _ in range(iterations):
        landed = np.rint(rendered * scale + shift).astype(np.int64)
        inside = (landed[:, 0] >= 0) & (landed[:, 0] < width) & (landed[:, 1] >= 0) & (landed[:, 1] < height)
        seeable = inside.copy()
        seeable[inside] = ~excused[landed[inside, 1], landed[inside, 0]]
        if seeable.sum() < 10:
            break
        part = rendered[seeable]
        new_scale = float(np.sqrt(len(ax) / len(part)))
        new_shift = target_centre - new_scale * part.mean(axis=0)
        converged = abs(new_scale - scale) < 1e-3 * scale and np.linalg.norm(new_shift - shift) < 0.25
        scale, shift = new_scale, new_shift
        if converged:
            break
    return scale, shift


def _describe(
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    samples: np.ndarray,
    silhouette: np.ndarray,
    position: Callable[[np.ndarray], np.ndarray],
    size: float,
    use_colour: bool,
    config: ClassicalScaleConfig,
) -> _View:
    """Descriptors of the sampled pixels of one image (see the module docstring).

    ``position`` maps ``(N, 2)`` pixels to their normalised position in the silhouette frame;
    ``size`` is the object's size in this image's pixels (it sets the normal operator's window).
    """
    ys, xs = np.nonzero(silhouette | samples)
    # Work in a crop around the object: filters cost what the object covers.
    margin = int(np.ceil(0.1 * size)) + 3
    x0, y0 = max(0, xs.min() - margin), max(0, ys.min() - margin)
    x1, y1 = min(depth.shape[1], xs.max() + margin + 1), min(depth.shape[0], ys.max() + margin + 1)
    crop_samples = samples[y0:y1, x0:x1]
    sv, su = np.nonzero(crop_samples)
    stride = max(1, int(np.ceil(np.sqrt(len(sv) / config.max_samples))))
    keep = (sv % stride == 0) & (su % stride == 0)
    sv, su = sv[keep], su[keep]
    pixels = np.stack([su + x0, sv + y0], axis=1).astype(np.float64)

    features = [config.position_weight * position(pixels)]
    if config.normal_weight > 0:
        crop_depth = depth[y0:y1, x0:x1]
        normals = _normals_from_depth(
            crop_depth,
            (crop_samples | silhouette[y0:y1, x0:x1]) & (crop_depth > 0),
            intrinsics,
            (x0, y0),
            max(1, round(config.normal_window * size)),
        )
        features.append(config.normal_weight * normals[sv, su])
    if use_colour:
        lab = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2LAB).astype(np.float64)
        # OpenCV's 8-bit Lab stores a*, b* offset by 128; chroma in units of 100 Lab units.
        chroma = (lab[sv, su, 1:] - 128.0) / 100.0
        features.append(config.colour_weight * chroma)
    return _View(pixels=pixels, descriptors=np.concatenate(features, axis=1), depth=depth, intrinsics=intrinsics)


def _normals_from_depth(
    depth: np.ndarray, valid: np.ndarray, intrinsics: CameraIntrinsics, offset: tuple[int, int], window: int
) -> np.ndarray:
    """``(h, w, 3)`` camera-facing unit normals of a depth crop, smoothed over ``window`` pixels.

    The depth is averaged over the valid pixels only (a normalised box filter), so the object's
    edge does not blend with the background; the normal is the cross product of the lifted
    surface's derivatives along u and v.
    """
    weight = valid.astype(np.float64)
    size = (2 * window + 1, 2 * window + 1)
    smooth = cv2.boxFilter(depth * weight, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(weight, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    z = np.where(count > 0, smooth / np.maximum(count, 1e-9), 0.0)
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    x = (u + offset[0] - intrinsics.cx) * z / intrinsics.fx
    y = (v + offset[1] - intrinsics.cy) * z / intrinsics.fy
    points = np.stack([x, y, z], axis=-1)
    step = max(1, window // 2)
    du = np.zeros_like(points)
    dv = np.zeros_like(points)
    du[:, step:-step] = points[:, 2 * step :] - points[:, : -2 * step]
    dv[step:-step] = points[2 * step :] - points[: -2 * step]
    normal = np.cross(du, dv)
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(norm > 0, normal / np.maximum(norm, 1e-12), 0.0)
    # Face the camera (negative z in the OpenCV frame).
    normal[normal[..., 2] > 0] *= -1
    return normal


def _mutual_nearest(a: np.ndarray, b: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)`` with ``b[j]`` nearest to ``a[i]`` and ``a[i]`` nearest to ``b[j]``."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    distance_ab, nearest_ab = cKDTree(b).query(a)
    _, nearest_ba = cKDTree(a).query(b)
    mutual = (nearest_ba[nearest_ab] == np.arange(len(a))) & (distance_ab <= max_distance)
    return np.nonzero(mutual)[0], nearest_ab[mutual]


def _erode(mask: np.ndarray, pixels: int) -> np.ndarray:
    if pixels <= 0:
        return mask.astype(bool)
    kernel = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
