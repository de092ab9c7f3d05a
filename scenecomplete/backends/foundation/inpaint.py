"""Inpaint stage over a diffusion inpainting model: the paper's amodal completion.

Input construction is the paper's (:func:`scenecomplete.stages.shared.inpainting_input`): the
object alone on white in a slightly enlarged box, and as the inpaint mask the union of the
other objects' masks (the only places where this object can be hidden). The model paints the
hidden part of the object into that mask; what is not white afterwards, connected to the
visible pixels, is the object's amodal extent.

Per call:

1. The crop is fitted into the model's square input (``resolution``, 512 for SD 1.5/2): scaled
   to fit, keeping its aspect, and padded with white (mask: not paintable). The inpaint mask
   is dilated by ``mask_dilation_px`` model pixels, because a segmenter's occluder masks stop
   a pixel or two short of the true edge and the object must be allowed to continue there.
2. The model runs with the prompt ``prompt_template`` filled with the object's text prompt,
   ``steps`` denoising steps, ``guidance_scale``, and a ``torch.Generator`` seeded with the
   stage's seed (the process's global generators are never touched).
3. The painted square is cut back to the crop and resized to it. Outside the (dilated) mask the
   original pixels are kept, so the visible object is never altered.
4. Amodal mask: pixels of the painted region that are not white (any channel below
   ``255 - white_threshold``), united with the visible mask, restricted to the connected
   components that touch the visible mask (a separate blob is something else the model drew),
   holes filled. The result always contains the visible mask.
5. The view: the amodal mask in the full frame and the object's pixels (observed or painted) on
   white in the full frame.

Two model families:

- ``architecture="sd_inpaint"`` (default): any diffusers inpainting pipeline folder
  (``AutoPipelineForInpainting``: Stable Diffusion 1.5/2 inpainting, SDXL inpainting, ...),
  with an optional LoRA adapter in the diffusers format that
  :mod:`scenecomplete.training.lora_train` writes (``pytorch_lora_weights.safetensors``),
  loaded with ``pipeline.load_lora_weights`` (peft backend).
- ``architecture="brushnet"``: the paper's BrushNet. BrushNet is not in diffusers releases; its
  authors ship a fork (``pip install -e`` of the ``BrushNet`` repository's diffusers) that adds
  ``StableDiffusionBrushNetPipeline`` and ``BrushNetModel``. It is used when importable; the
  LoRA adapter is then a peft adapter folder (``adapter_config.json``) applied to the BrushNet
  branch with ``PeftModel.from_pretrained``, as the paper's code does.

If no other object overlaps the box there is nothing that can hide the object, and the model is
not run: the view is the visible mask itself.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import cv2
import numpy as np
from pydantic import Field, field_validator
from scipy import ndimage

from scenecomplete.backends.foundation._common import (
    DIFFUSERS_FILES,
    TorchBackendConfig,
    Weights,
    find_local_dir,
    load_once,
    package_check,
    release,
    require,
    weights_digest,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.stages.checks import Check, probe
from scenecomplete.stages.contracts import AmodalView, SceneContext
from scenecomplete.stages.shared import inpainting_input

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

DEFAULT_PROMPT_TEMPLATE = "a photo of a {prompt}, white background"
"""The inpainter's text prompt; the LoRA training captions (:mod:`scenecomplete.training.lora_data`) use the same."""

LORA_WEIGHT_NAME = "pytorch_lora_weights.safetensors"
"""File name of a diffusers-format LoRA adapter (what ``save_lora_weights`` writes)."""

PEFT_ADAPTER_CONFIG = "adapter_config.json"
"""Marker file of a peft-format adapter folder (BrushNet LoRA)."""

BRUSHNET_INSTALL = (
    "BrushNet is not part of diffusers releases: clone https://github.com/TencentARC/BrushNet and "
    "`pip install -e .` in it (its diffusers fork adds StableDiffusionBrushNetPipeline), or use "
    "architecture='sd_inpaint'"
)
BRUSHNET_WEIGHTS = (
    "BrushNet's README (https://github.com/TencentARC/BrushNet) links its checkpoints "
    "(random_mask_brushnet_ckpt) and the SD 1.5 base model the paper used (realisticVisionV60B1_v51VAE)"
)


class DiffusionInpaintConfig(TorchBackendConfig):
    """Amodal completion by a diffusion inpainting model (SD inpainting or BrushNet), optional LoRA."""

    stage: ClassVar[str] = "inpaint"
    name: ClassVar[str] = "diffusion"
    version: ClassVar[str] = "1"

    weights: ClassVar[dict[str, Weights]] = {
        "model_dir": Weights(
            hf_id="stabilityai/stable-diffusion-2-inpainting",
            folder="sd2-inpainting",
            what="diffusion inpainting pipeline",
            markers=("model_index.json",),
            include=DIFFUSERS_FILES,
        ),
        # BrushNet's checkpoints are distributed from its README (not the Hugging Face hub).
        "brushnet_dir": Weights(hf_id="TencentARC/BrushNet", folder="brushnet", what="BrushNet", how_to_get=BRUSHNET_WEIGHTS),
    }
    packages: ClassVar[tuple[str, ...]] = ("torch", "diffusers", "transformers")
    gpu_need_gib: ClassVar[float] = 6.0  # SD 2 inpainting (UNet 865 M + OpenCLIP-H 340 M + VAE 84 M), float16, 512 px

    def needed_weights(self) -> dict[str, Weights]:
        if self.architecture != "brushnet":
            return {"model_dir": self.weights["model_dir"]}
        base = replace(self.weights["model_dir"], folder="brushnet-base", how_to_get=BRUSHNET_WEIGHTS)
        return {"model_dir": base, "brushnet_dir": self.weights["brushnet_dir"]}

    def checks(self) -> list[Check]:
        found = super().checks()
        if self.lora_dir is not None:
            found.append(package_check("peft", backend="inpaint.diffusion (LoRA)"))
            found.append(probe("weights", "LoRA adapter (lora_dir)", lambda: str(self.lora_path())))
        return found

    architecture: Literal["sd_inpaint", "brushnet"] = Field(
        default="sd_inpaint", description="Model family: a diffusers inpainting pipeline, or BrushNet (needs its diffusers fork)."
    )
    model_dir: str | None = Field(
        default=None,
        description="Diffusers pipeline folder (model_index.json): the inpainting model, or BrushNet's base SD model "
        "(None: $SCENECOMPLETE_WEIGHTS_DIR/sd2-inpainting or .../brushnet-base).",
    )
    brushnet_dir: str | None = Field(
        default=None, description="BrushNet checkpoint folder (config.json), for architecture='brushnet'."
    )
    lora_dir: str | None = Field(
        default=None, description="LoRA adapter folder (the YCB adaptation); None: the base model alone."
    )
    lora_scale: float = Field(default=1.0, ge=0.0, le=2.0, description="Strength of the LoRA adapter.")
    prompt_template: str = Field(
        default=DEFAULT_PROMPT_TEMPLATE,
        description="Text prompt; {prompt} is replaced by the object's prompt (e.g. 'red mug').",
    )
    default_prompt: str = Field(
        default="object", min_length=1, description="Object prompt used when the scene context carries none."
    )
    negative_prompt: str = Field(default="", description="Negative prompt (empty: none).")
    steps: int = Field(default=50, ge=1, le=1000, description="Denoising steps.")
    guidance_scale: float = Field(default=7.5, ge=0.0, description="Classifier-free guidance scale.")
    brushnet_conditioning_scale: float = Field(
        default=1.0, ge=0.0, description="Weight of the BrushNet branch (architecture='brushnet')."
    )
    scheduler: Literal["pipeline", "unipc", "ddim"] = Field(
        default="unipc", description="Sampler: the pipeline's own, UniPC (the paper's BrushNet setting) or DDIM."
    )
    resolution: int = Field(default=512, ge=16, multiple_of=8, description="Square model input size, pixels.")
    margin: float = Field(default=0.2, ge=0.0, le=2.0, description="Box enlargement per side, fraction of the box size.")
    mask_dilation_px: int = Field(default=4, ge=0, le=64, description="Inpaint mask dilation, model pixels.")
    white_threshold: int = Field(
        default=30, ge=1, le=254, description="A pixel is background when every channel is above 255 minus this."
    )

    @field_validator("prompt_template")
    @classmethod
    def _has_placeholder(cls, value: str) -> str:
        if "{prompt}" not in value:
            raise ValueError("prompt_template must contain '{prompt}'")
        return value

    def build(self) -> DiffusionInpainter:
        return DiffusionInpainter(self)

    # Weights: a diffusers pipeline folder is marked by model_index.json (not config.json), so
    # this config resolves its folders itself; a BrushNet checkpoint is a model folder.
    def weights_path(self, field: str) -> Path:
        if field == "model_dir":
            spec = self.weights[field]
            brushnet = self.architecture == "brushnet"
            return find_local_dir(
                self.model_dir,
                owner="DiffusionInpaintConfig.model_dir",
                folder="brushnet-base" if brushnet else spec.folder,
                markers=("model_index.json",),
                what="BrushNet's base Stable Diffusion 1.5 pipeline" if brushnet else "the diffusion inpainting pipeline",
                how_to_get=BRUSHNET_WEIGHTS if brushnet else f"On a machine with network: {spec.download_command('<folder>')}",
            )
        if field == "brushnet_dir":
            return find_local_dir(
                self.brushnet_dir,
                owner="DiffusionInpaintConfig.brushnet_dir",
                folder=self.weights[field].folder,
                markers=("config.json",),
                what="the BrushNet checkpoint",
                how_to_get=BRUSHNET_WEIGHTS,
            )
        raise KeyError(field)

    def lora_path(self) -> Path | None:
        """The LoRA adapter folder, checked for the format the architecture loads; None if unset."""
        if self.lora_dir is None:
            return None
        path = Path(self.lora_dir).expanduser()
        marker = PEFT_ADAPTER_CONFIG if self.architecture == "brushnet" else LORA_WEIGHT_NAME
        if not (path / marker).is_file():
            kind = "a peft adapter folder" if self.architecture == "brushnet" else "a diffusers LoRA folder"
            raise BackendUnavailable(
                f"DiffusionInpaintConfig.lora_dir = {str(path)!r} is not {kind} (no {marker}); train one with "
                "`python -m scenecomplete.training.lora_train --data DIR --base DIR --out DIR`"
            )
        return path

    def key_version(self) -> str:
        """``version`` + the digests of the weights actually used (model, BrushNet, LoRA)."""
        parts = [self.version, f"model.{weights_digest(self.weights_path('model_dir'))}"]
        if self.architecture == "brushnet":
            parts.append(f"brushnet.{weights_digest(self.weights_path('brushnet_dir'))}")
        lora = self.lora_path()
        if lora is not None:
            parts.append(f"lora.{weights_digest(lora)}")
        return "+".join(parts)

    def key_params(self) -> dict[str, Any]:
        params = super().key_params()
        params.pop("lora_dir", None)  # keyed by content in key_version, not by where it lies
        return params


# ---------------------------------------------------------------------------- pure steps


@dataclass(frozen=True)
class Placement:
    """Where a crop sits in the model's square input.

    Attributes:
        size: the square's side, pixels.
        top, left: offset of the resized crop in the square, pixels.
        height, width: the resized crop's size inside the square, pixels.
        source_shape: ``(h, w)`` of the crop before resizing.
    """

    size: int
    top: int
    left: int
    height: int
    width: int
    source_shape: tuple[int, int]


def fit_to_square(image: np.ndarray, mask: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, Placement]:
    """Scale an ``(h, w, 3)`` uint8 crop and its ``(h, w)`` bool mask into a ``size`` square.

    The aspect ratio is kept; the image is padded with white and the mask with False (the
    padding is background, never painted). Returns the ``(size, size, 3)`` image, the
    ``(size, size)`` mask and the placement that :func:`unfit_from_square` inverts.
    """
    h, w = mask.shape
    factor = size / max(h, w)
    height, width = max(1, min(size, round(h * factor))), max(1, min(size, round(w * factor)))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (width, height), interpolation=interpolation)
    resized_mask = cv2.resize(mask.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST).astype(bool)
    top, left = (size - height) // 2, (size - width) // 2
    square = np.full((size, size, 3), 255, np.uint8)
    square[top : top + height, left : left + width] = resized
    square_mask = np.zeros((size, size), bool)
    square_mask[top : top + height, left : left + width] = resized_mask
    return square, square_mask, Placement(size, top, left, height, width, (h, w))


def unfit_from_square(square: np.ndarray, placement: Placement) -> np.ndarray:
    """The crop region of a ``(size, size, ...)`` model output, resized back to the crop's shape."""
    p = placement
    region = square[p.top : p.top + p.height, p.left : p.left + p.width]
    h, w = p.source_shape
    if region.dtype == bool:
        return cv2.resize(region.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    interpolation = cv2.INTER_AREA if (h < p.height or w < p.width) else cv2.INTER_LINEAR
    return cv2.resize(region, (w, h), interpolation=interpolation)


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """``(H, W)`` bool mask grown by a disc of ``radius`` pixels (unchanged for 0)."""
    if radius <= 0 or not mask.any():
        return mask.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def amodal_mask_from_painted(
    painted: np.ndarray, visible: np.ndarray, paint_region: np.ndarray, *, white_threshold: int = 30
) -> np.ndarray:
    """The amodal mask of an object from its inpainted crop.

    Args:
        painted: ``(h, w, 3)`` uint8 crop after inpainting (object on white).
        visible: ``(h, w)`` bool visible mask of the object.
        paint_region: ``(h, w)`` bool pixels the model was allowed to paint.
        white_threshold: a pixel is background when every channel exceeds ``255 - white_threshold``.

    Returns:
        ``(h, w)`` bool: the visible mask plus the painted non-white pixels connected to it
        (8-connectivity), holes filled. Always a superset of ``visible``.
    """
    visible = visible.astype(bool)
    non_white = np.any(painted < 255 - white_threshold, axis=-1)
    candidate = visible | (non_white & paint_region)
    labels, _ = ndimage.label(candidate, structure=np.ones((3, 3), bool))
    touching = np.unique(labels[visible])
    touching = touching[touching > 0]
    amodal = np.isin(labels, touching)
    return ndimage.binary_fill_holes(amodal) | visible


def object_prompt(context: SceneContext, object_index: int, default: str) -> str:
    """The object's text prompt from the scene context, else ``default``."""
    if object_index >= len(context.prompts):
        return default
    return context.prompts[object_index].text.strip() or default


# ---------------------------------------------------------------------------- backend


class DiffusionInpainter:
    """The ``inpaint`` stage's diffusion backend (see the module docstring).

    The pipeline is not held by this object: every call fetches it from the per-process model
    cache (``_common.load_once``), so ``_common.release()`` can free the GPU between stages.
    """

    def __init__(self, config: DiffusionInpaintConfig) -> None:
        self.config = config
        # Fail at build time, before any GPU work, when the set-up is incomplete.
        self._check_available()

    def release(self) -> int:
        """Drop this inpainter's pipeline from the process cache and free its GPU memory."""
        key = pipeline_key(self.config)
        return release(lambda cached: cached == key)

    def _check_available(self) -> None:
        require("diffusers", backend="inpaint.diffusion")
        self.config.weights_path("model_dir")
        if self.config.architecture == "brushnet":
            _brushnet_classes()
            self.config.weights_path("brushnet_dir")
        if self.config.lora_path() is not None:
            require("peft", backend="inpaint.diffusion (LoRA)")

    # -- the stage

    def inpaint(self, context: SceneContext, object_index: int, seed: int) -> AmodalView:
        """The object's amodal mask and appearance (see the module docstring)."""
        cfg = self.config
        frame = context.frame
        prepared = inpainting_input(frame.rgb, context.masks, object_index, margin=cfg.margin)
        if not prepared.inpaint_mask.any():
            # Nothing overlaps the box: nothing can hide the object, its visible mask is amodal.
            return _full_frame_view(prepared.image, prepared.object_mask, prepared.crop, frame.rgb.shape[:2])
        square, square_mask, placement = fit_to_square(prepared.image, prepared.inpaint_mask, cfg.resolution)
        square_mask = dilate_mask(square_mask, cfg.mask_dilation_px)
        prompt = cfg.prompt_template.format(prompt=object_prompt(context, object_index, cfg.default_prompt))
        painted_square = self.paint(square, square_mask, prompt, seed)
        if painted_square.shape != square.shape or painted_square.dtype != np.uint8:
            raise RuntimeError(
                f"inpainting model returned {painted_square.shape} {painted_square.dtype}, expected {square.shape} uint8"
            )
        # The dilation may reach over visible object pixels; those are known and kept as seen.
        paint_region = (unfit_from_square(square_mask, placement) | prepared.inpaint_mask) & ~prepared.object_mask
        painted = unfit_from_square(painted_square, placement)
        composite = np.where(paint_region[..., None], painted, prepared.image)
        amodal = amodal_mask_from_painted(
            composite, prepared.object_mask, paint_region, white_threshold=cfg.white_threshold
        )
        log.debug("object %d: amodal %d px from visible %d px", object_index, amodal.sum(), prepared.object_mask.sum())
        return _full_frame_view(composite, amodal, prepared.crop, frame.rgb.shape[:2])

    # -- the model (a test replaces this method in a subclass to check the steps around it)

    def paint(self, image: np.ndarray, mask: np.ndarray, prompt: str, seed: int) -> np.ndarray:
        """Run the model once.

        Args:
            image: ``(S, S, 3)`` uint8 model input, object on white.
            mask: ``(S, S)`` bool, where the model may paint.
            prompt: the text prompt.
            seed: seeds a ``torch.Generator`` on the model's device.

        Returns:
            ``(S, S, 3)`` uint8 painted image.
        """
        import torch
        from PIL import Image

        cfg = self.config
        pipe = load_pipeline(cfg)
        device = cfg.torch_device()
        generator = torch.Generator(device=device).manual_seed(int(seed))
        mask_image = Image.fromarray(mask.astype(np.uint8) * 255)
        kwargs: dict[str, Any] = dict(
            prompt=prompt,
            negative_prompt=cfg.negative_prompt or None,
            num_inference_steps=cfg.steps,
            guidance_scale=cfg.guidance_scale,
            generator=generator,
            output_type="np",
        )
        if cfg.architecture == "brushnet":
            # BrushNet takes the masked-out image (the region to paint blacked out), as in its
            # authors' and the paper's code.
            masked = np.where(mask[..., None], 0, image).astype(np.uint8)
            kwargs.update(image=Image.fromarray(masked), mask=mask_image.convert("RGB"))
            kwargs["brushnet_conditioning_scale"] = cfg.brushnet_conditioning_scale
        else:
            kwargs.update(image=Image.fromarray(image), mask_image=mask_image, height=image.shape[0], width=image.shape[1])
        with torch.inference_mode():
            result = pipe(**kwargs).images[0]
        result = np.asarray(result)
        if result.dtype != np.uint8:
            result = np.clip(np.rint(result * 255.0), 0, 255).astype(np.uint8)
        if result.shape[:2] != image.shape[:2]:
            result = cv2.resize(result, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)
        return result


def _full_frame_view(
    crop_rgb: np.ndarray, crop_mask: np.ndarray, crop: tuple[int, int, int, int], shape: tuple[int, int]
) -> AmodalView:
    x0, y0, x1, y1 = crop
    mask = np.zeros(shape, bool)
    mask[y0:y1, x0:x1] = crop_mask
    rgb = np.full((*shape, 3), 255, np.uint8)
    rgb[y0:y1, x0:x1][crop_mask] = crop_rgb[crop_mask]
    return AmodalView(mask=mask, rgb=rgb, crop=crop)


# ---------------------------------------------------------------------------- loading


def _brushnet_classes() -> tuple[Any, Any]:
    diffusers = require("diffusers", backend="inpaint.diffusion")
    pipeline = getattr(diffusers, "StableDiffusionBrushNetPipeline", None)
    model = getattr(diffusers, "BrushNetModel", None)
    if pipeline is None or model is None:
        raise BackendUnavailable(f"architecture='brushnet' needs BrushNet's pipeline, which is not importable. {BRUSHNET_INSTALL}")
    return pipeline, model


def pipeline_key(config: DiffusionInpaintConfig) -> tuple[Any, ...]:
    """The model-cache key of a config's pipeline: everything that changes the loaded object."""
    brushnet_dir = config.weights_path("brushnet_dir") if config.architecture == "brushnet" else None
    return (
        "inpaint.diffusion",
        config.architecture,
        str(config.weights_path("model_dir")),
        str(brushnet_dir),
        str(config.lora_path()),
        config.lora_scale,
        config.scheduler,
        config.torch_device(),
        str(config.torch_dtype()),
    )


def load_pipeline(config: DiffusionInpaintConfig) -> Any:
    """The configured pipeline on its device, loaded once per process (timed, logged once)."""
    device, dtype = config.torch_device(), config.torch_dtype()
    model_dir = config.weights_path("model_dir")
    brushnet_dir = config.weights_path("brushnet_dir") if config.architecture == "brushnet" else None
    lora = config.lora_path()
    key = pipeline_key(config)
    what = f"{config.architecture} inpainting model from {model_dir}" + (f" with LoRA {lora}" if lora else "")
    return load_once(key, lambda: _load(config, model_dir, brushnet_dir, lora, device, dtype), what)


def _load(
    config: DiffusionInpaintConfig,
    model_dir: Path,
    brushnet_dir: Path | None,
    lora: Path | None,
    device: str,
    dtype: torch.dtype,
) -> Any:
    diffusers = require("diffusers", backend="inpaint.diffusion")
    extra: dict[str, Any] = {}
    index = json.loads((model_dir / "model_index.json").read_text())
    if index.get("safety_checker") not in (None, [None, None]):
        # The safety checker blanks images it flags; an object on white is never what it is for.
        extra.update(safety_checker=None, requires_safety_checker=False)
    if config.architecture == "brushnet":
        pipeline_class, model_class = _brushnet_classes()
        brushnet = model_class.from_pretrained(str(brushnet_dir), torch_dtype=dtype, local_files_only=True)
        if lora is not None:
            peft = require("peft", backend="inpaint.diffusion (LoRA)")
            brushnet = peft.PeftModel.from_pretrained(brushnet, str(lora))
        pipe = pipeline_class.from_pretrained(
            str(model_dir), brushnet=brushnet, torch_dtype=dtype, local_files_only=True, low_cpu_mem_usage=False, **extra
        )
    else:
        pipe = diffusers.AutoPipelineForInpainting.from_pretrained(
            str(model_dir), torch_dtype=dtype, local_files_only=True, **extra
        )
        if lora is not None:
            require("peft", backend="inpaint.diffusion (LoRA)")
            pipe.load_lora_weights(str(lora), adapter_name="scenecomplete")
            pipe.set_adapters(["scenecomplete"], adapter_weights=[config.lora_scale])
    if config.scheduler == "unipc":
        pipe.scheduler = diffusers.UniPCMultistepScheduler.from_config(pipe.scheduler.config)
    elif config.scheduler == "ddim":
        pipe.scheduler = diffusers.DDIMScheduler.from_config(pipe.scheduler.config)
    pipe.set_progress_bar_config(disable=True)
    return pipe.to(device)
