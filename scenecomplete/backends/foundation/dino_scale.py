"""Scale stage with DINOv2 descriptors: the paper's dense-correspondence scale estimate.

The recipe is the classical backend's (:mod:`scenecomplete.backends.classical.scale`) with a
learned descriptor in place of the hand-made one:

1. The generated mesh is rendered from the generator's default view
   (:func:`~scenecomplete.geometry.render.render_mesh`), zoomed so the object fills about
   ``resolution`` pixels: DINOv2 sees a crisp render rather than an upsampled small one.
2. Both images are cropped around the object (the amodal view on white for the observation,
   the render on white for the mesh), resized so the longer side is ``resolution`` (a
   multiple of the 14-pixel patch), and passed through DINOv2 (ViT-S/14 by default). The
   patch tokens of the last layer, L2-normalised, are dense descriptors on the patch grid.
3. Patches are matched at their centres: an observed patch counts when its centre pixel is
   visible with valid depth, a render patch when its centre hits the mesh. Matches are mutual
   nearest neighbours in cosine similarity, at least ``min_similarity``.
4. Matches are lifted to 3D (frame depth; rendered depth, taken back to the mesh frame) by
   :func:`~scenecomplete.stages.shared.lift_pixels`, and the scale is
   :func:`~scenecomplete.stages.shared.scale_from_correspondences`.

A metric shape keeps scale 1.0 by default (``trust_metric``), as in the classical backend; a
non-metric shape whose matching fails raises
:class:`~scenecomplete.backends.classical.scale.ScaleEstimationError` (the same error class
for both backends, so orchestration treats them alike).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field

from scenecomplete.backends.foundation._common import (
    TRANSFORMERS_FILES,
    TorchBackendConfig,
    Weights,
    image_normalisation,
    load_once,
    release,
    require,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.geometry.render import render_mesh
from scenecomplete.model import CameraIntrinsics
from scenecomplete.stages.contracts import GeneratedShape, GenerationInput
from scenecomplete.stages.shared import (
    ScaleEstimate,
    ScaleEstimationError,
    bounding_box,
    enlarge_box,
    estimate_scale,
    lift_pixels,
)

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

BACKEND = "scale.dinov2"


class Dinov2ScaleConfig(TorchBackendConfig):
    """Dense DINOv2 patch-descriptor matching between the object's crop and the mesh render."""

    stage: ClassVar[str] = "scale"
    name: ClassVar[str] = "dinov2"
    version: ClassVar[str] = "1"
    weights: ClassVar[dict[str, Weights]] = {
        "dinov2_dir": Weights("facebook/dinov2-small", "dinov2-small", "DINOv2", include=TRANSFORMERS_FILES)
    }
    packages: ClassVar[tuple[str, ...]] = ("torch", "transformers")
    gpu_need_gib: ClassVar[float] = 1.0  # ViT-S/14 (22 M), two 448 px crops

    dinov2_dir: str | None = Field(
        default=None, description="Local DINOv2 folder (None: $SCENECOMPLETE_WEIGHTS_DIR/dinov2-small or the HF cache)."
    )
    resolution: int = Field(
        default=448, ge=28, description="Longer side of each crop fed to DINOv2, pixels (rounded to whole patches)."
    )
    crop_margin: float = Field(
        default=0.1, ge=0, le=1, description="Crop box enlargement per side, fraction of the box."
    )
    min_similarity: float = Field(
        default=0.2, ge=-1, le=1, description="Mutual matches with a lower cosine similarity are dropped."
    )
    min_matches: int = Field(default=10, ge=3, description="Fewer matches than this is a failed estimate.")
    trim: float = Field(
        default=0.1, ge=0.0, lt=0.5, description="Fraction of extreme correspondences dropped by the scale estimate."
    )
    max_zoom: float = Field(default=8.0, gt=1.0, description="Largest factor the render's intrinsics may be zoomed by.")
    trust_metric: bool = Field(
        default=True,
        description="Return 1.0 for shapes marked metric without estimating (False: estimate them too, as a check).",
    )

    def build(self) -> Dinov2Scaler:
        return Dinov2Scaler(self)


@dataclass(frozen=True, eq=False)
class PatchDescriptors:
    """Dense descriptors of one crop.

    Attributes:
        features: ``(gh, gw, D)`` float32 unit-length patch descriptors.
        centres: ``(gh, gw, 2)`` float64 ``(u, v)`` of each patch centre in the full image.
    """

    features: np.ndarray
    centres: np.ndarray


@dataclass(frozen=True, eq=False)
class _Dinov2:
    model: Any
    mean: torch.Tensor  # (1, 3, 1, 1)
    std: torch.Tensor
    patch: int


class Dinov2Scaler:
    """The ``scale`` stage's DINOv2 backend (see the module docstring)."""

    def __init__(self, config: Dinov2ScaleConfig) -> None:
        require("transformers", backend=BACKEND)
        require("torch", backend=BACKEND)
        self.config = config
        self.weights_dir = config.weights_path("dinov2_dir")
        self.device = config.torch_device()
        self.dtype = config.torch_dtype()

    # ------------------------------------------------------------------------ model

    def _key(self) -> tuple[str, ...]:
        return ("dinov2", str(self.weights_dir), self.device, str(self.dtype))

    def model(self) -> _Dinov2:
        """DINOv2, loaded on first use (once per process) and reused."""
        return load_once(self._key(), self._load, f"DINOv2 from {self.weights_dir} on {self.device} ({self.dtype})")

    def _load(self) -> _Dinov2:
        import torch
        from transformers import AutoModel

        try:
            model = AutoModel.from_pretrained(self.weights_dir, dtype=self.dtype, local_files_only=True)
        except (OSError, ValueError) as error:
            raise BackendUnavailable(f"DINOv2 weights in {self.weights_dir} could not be loaded: {error}") from error
        mean, std = image_normalisation(self.weights_dir)
        shape = (1, 3, 1, 1)
        return _Dinov2(
            model=model.to(self.device).eval(),
            mean=torch.tensor(mean, dtype=self.dtype, device=self.device).view(shape),
            std=torch.tensor(std, dtype=self.dtype, device=self.device).view(shape),
            patch=int(model.config.patch_size),
        )

    def release(self) -> int:
        """Drop DINOv2 from the process cache and free its GPU memory."""
        key = self._key()
        return release(lambda k: k == key)

    # ------------------------------------------------------------------------ stage

    def scale(self, request: GenerationInput, shape: GeneratedShape) -> float:
        """Factor that takes the generated mesh to metres (≈1 for a metric generator)."""
        estimate = self.estimate(request, shape)
        log.info("object %d: scale %.4f (%s)", request.object_index, estimate.scale, estimate.reason)
        return estimate.scale

    def estimate(self, request: GenerationInput, shape: GeneratedShape) -> ScaleEstimate:
        """The estimate with its match count and reason (same policy as the classical backend).

        A metric shape whose matching fails keeps 1.0 and says why; a non-metric one raises
        :class:`ScaleEstimationError`.
        """
        return estimate_scale(
            request,
            shape,
            self.match,
            trust_metric=self.config.trust_metric,
            min_matches=self.config.min_matches,
            trim=self.config.trim,
            descriptor="DINOv2 patch",
        )

    def match(self, request: GenerationInput, shape: GeneratedShape) -> tuple[np.ndarray, np.ndarray]:
        """Matched 3D points: ``(M, 3)`` observed (camera frame, metres) and ``(M, 3)`` generated (mesh frame).

        Raises :class:`ScaleEstimationError` when either side has nothing to match.
        """
        frame = request.context.frame
        visible = request.visible_mask.astype(bool)
        samples = visible & frame.valid_depth
        if samples.sum() < 3:
            raise ScaleEstimationError(f"object {request.object_index}: no visible pixels with valid depth")
        amodal = request.amodal.mask.astype(bool) | visible

        camera_from_mesh = shape.view_pose.as_matrix()
        intrinsics = shape.view_intrinsics
        rendered = render_mesh(shape.mesh, intrinsics, camera_from_mesh)
        if rendered.mask.sum() < 3:
            raise ScaleEstimationError(f"object {request.object_index}: the mesh is not visible from its default view")
        x0, y0, x1, y1 = bounding_box(rendered.mask)
        zoom = float(
            np.clip(self.config.resolution / max(x1 - x0, y1 - y0), 1.0 / self.config.max_zoom, self.config.max_zoom)
        )
        if abs(zoom - 1.0) > 0.05:
            intrinsics = intrinsics.scaled(zoom)
            rendered = render_mesh(shape.mesh, intrinsics, camera_from_mesh)
            if rendered.mask.sum() < 3:
                raise ScaleEstimationError(f"object {request.object_index}: the zoomed render is empty")

        observed = self.describe(np.asarray(request.amodal.rgb), amodal)
        generated = self.describe(rendered.rgb, rendered.mask)
        obs_pixels, obs_features = _patches_on(observed, samples)
        gen_pixels, gen_features = _patches_on(generated, rendered.mask)
        obs_index, gen_index = mutual_nearest_neighbours(obs_features, gen_features, self.config.min_similarity)
        return _lift_matches(
            obs_pixels[obs_index],
            frame.depth,
            frame.intrinsics,
            gen_pixels[gen_index],
            rendered.depth,
            intrinsics,
            camera_from_mesh,
        )

    def describe(self, rgb: np.ndarray, silhouette: np.ndarray) -> PatchDescriptors:
        """DINOv2 patch descriptors of the crop around ``silhouette`` in an ``(H, W, 3)`` uint8 image."""
        import cv2
        import torch

        dino = self.model()
        x0, y0, x1, y1 = enlarge_box(bounding_box(silhouette), self.config.crop_margin, silhouette.shape)
        crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
        height, width = crop.shape[:2]
        factor = self.config.resolution / max(height, width)
        grid_h = max(1, round(height * factor / dino.patch))
        grid_w = max(1, round(width * factor / dino.patch))
        size = (grid_w * dino.patch, grid_h * dino.patch)
        interpolation = cv2.INTER_AREA if size[0] < width else cv2.INTER_LINEAR
        resized = cv2.resize(crop, size, interpolation=interpolation)
        pixels = torch.from_numpy(resized).to(self.device).permute(2, 0, 1)[None].to(self.dtype) / 255.0
        pixels = (pixels - dino.mean) / dino.std
        with torch.no_grad():
            tokens = dino.model(pixel_values=pixels).last_hidden_state[0]  # (prefix + gh * gw, D)
        # The CLS token (and registers, in the variant with registers) come first.
        patches = tokens[tokens.shape[0] - grid_h * grid_w :].float()
        patches = torch.nn.functional.normalize(patches, dim=-1)
        features = patches.reshape(grid_h, grid_w, -1).cpu().numpy()
        # Patch (i, j) covers crop pixels [j, j + 1) * width / grid_w horizontally; its centre:
        u = x0 + (np.arange(grid_w) + 0.5) * width / grid_w - 0.5
        v = y0 + (np.arange(grid_h) + 0.5) * height / grid_h - 0.5
        centres = np.stack(np.meshgrid(u, v), axis=-1)
        return PatchDescriptors(features=features, centres=centres)


# ---------------------------------------------------------------------------- matching


def mutual_nearest_neighbours(a: np.ndarray, b: np.ndarray, min_similarity: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)`` of ``(N, D)`` and ``(M, D)`` unit vectors that are each other's most similar.

    Similarity is the dot product (cosine for unit vectors); pairs below ``min_similarity``
    are dropped. Returns two ``(K,)`` int arrays.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    similarity = a @ b.T  # (N, M); a few thousand patches a side at most
    best_b = similarity.argmax(axis=1)
    best_a = similarity.argmax(axis=0)
    rows = np.arange(len(a))
    mutual = (best_a[best_b] == rows) & (similarity[rows, best_b] >= min_similarity)
    return rows[mutual], best_b[mutual]


def _patches_on(descriptors: PatchDescriptors, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 2)`` centre pixels and ``(N, D)`` features of the patches whose centre lies on ``mask``."""
    centres = descriptors.centres.reshape(-1, 2)
    features = descriptors.features.reshape(len(centres), -1)
    uv = np.round(centres).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < mask.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < mask.shape[0])
    on = np.zeros(len(uv), bool)
    on[inside] = mask[uv[inside, 1], uv[inside, 0]]
    return centres[on], features[on]


def _lift_matches(
    obs_pixels: np.ndarray,
    obs_depth: np.ndarray,
    obs_intrinsics: CameraIntrinsics,
    gen_pixels: np.ndarray,
    gen_depth: np.ndarray,
    gen_intrinsics: CameraIntrinsics,
    camera_from_mesh: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Matched ``(M, 3)`` observed (camera frame) and generated (mesh frame) points, valid on both sides."""
    observed, obs_valid = lift_pixels(obs_pixels, obs_depth, obs_intrinsics)
    generated, gen_valid = lift_pixels(gen_pixels, gen_depth, gen_intrinsics)
    both = obs_valid & gen_valid
    # lift_pixels returns only the valid rows; keep the pairs valid on both sides.
    observed = observed[both[obs_valid]]
    generated = generated[both[gen_valid]]
    mesh_from_camera = np.linalg.inv(camera_from_mesh)
    return observed, generated @ mesh_from_camera[:3, :3].T + mesh_from_camera[:3, 3]
