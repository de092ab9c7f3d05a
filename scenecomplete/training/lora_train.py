"""LoRA fine-tuning of an inpainting UNet on the :mod:`~scenecomplete.training.lora_data` set: the paper's adaptation.

The recipe (diffusers' LoRA fine-tuning, applied to the inpainting objective):

- **Model**: a diffusers inpainting pipeline folder (``--base``; e.g. Stable Diffusion 2
  inpainting). Its UNet must take 9 input channels. VAE, text encoder and UNet are frozen; a
  peft ``LoraConfig`` adapter of rank ``rank`` (``alpha`` scaling) is added to the UNet's
  attention projections (``to_q``, ``to_k``, ``to_v``, ``to_out.0``), the only trained weights.
- **Objective**: the standard noise-prediction loss on the masked-inpainting input, built as the
  inpainting pipeline builds it at inference: ``latents = VAE(image) * s``, ``masked_image =
  image * (mask < 0.5)`` (images in ``[-1, 1]``), ``masked_latents = VAE(masked_image) * s``,
  the mask resized to the latent grid; a random timestep ``t``, noise ``n``, and the UNet input
  ``concat(noisy_latents(t, n), mask, masked_latents)`` (9 channels) conditioned on the
  caption's text embedding; the loss is the MSE to ``n`` (or to the velocity for a
  v-prediction scheduler).
- **Optimiser**: AdamW on the LoRA weights (kept in float32 even when the frozen weights are
  float16, with gradient scaling then), gradient clipping at 1.0.
- **Output**: ``OUT/pytorch_lora_weights.safetensors`` (diffusers' LoRA format, with the LoRA
  config as adapter metadata, so ``pipeline.load_lora_weights`` restores rank and alpha) and
  ``OUT/training.json`` (the parameters, the loss curve and the digests of base and data). The
  inpaint backend loads it with ``DiffusionInpaintConfig(lora_dir=OUT)``.

Randomness (adapter initialisation, sample order, noise, timesteps, VAE sampling) comes from
generators seeded by ``seed``; the process's global generators are left as they were.

Command line::

    python -m scenecomplete.training.lora_train --data DIR --base DIR --out DIR \\
        [--steps 2000] [--rank 8] [--lr 1e-4] [--batch-size 4] [--device auto] [--dtype auto]

The paper adapts BrushNet (its LoRA sits on the BrushNet branch); BrushNet is not part of
diffusers, so this trainer adapts the inpainting UNet of a diffusers pipeline, the
``architecture="sd_inpaint"`` model of the inpaint backend.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from scenecomplete.backends.foundation._common import (
    require,
    resolve_device,
    resolve_dtype,
    weights_digest,
)
from scenecomplete.backends.foundation.inpaint import LORA_WEIGHT_NAME
from scenecomplete.errors import InputError
from scenecomplete.training.lora_data import read_metadata

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

TARGET_MODULES = ("to_q", "to_k", "to_v", "to_out.0")
"""The UNet's attention projections (self- and cross-attention), where the adapter goes."""


@dataclass(frozen=True)
class LoraTrainingSettings:
    """Hyper-parameters of one fine-tuning run (all also command-line options)."""

    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 4
    """Samples per step."""
    learning_rate: float = 1e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    rank: int = 8
    """LoRA rank."""
    alpha: float = 8.0
    """LoRA alpha (the update is scaled by alpha / rank)."""
    resolution: int | None = None
    """Training image side, pixels (None: the dataset's)."""
    seed: int = 0
    """Seed of every generator the run uses."""
    device: str = "auto"
    """Torch device: auto, cpu, cuda, cuda:N."""
    dtype: str = "auto"
    """Dtype of the frozen weights: auto (float16 on CUDA), float32, float16, bfloat16."""
    max_grad_norm: float = 1.0
    """Gradient clipping norm."""
    log_every: int = 50
    """Log the mean loss every this many steps."""
    target_modules: tuple[str, ...] = TARGET_MODULES
    """UNet module names that get the adapter."""


@dataclass
class LoraTrainingResult:
    """What a run produced: the adapter folder and the loss of every step."""

    out: Path
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0


class InpaintingSamples:
    """The :mod:`~scenecomplete.training.lora_data` set as tensors: ``(3, S, S)`` image in ``[-1, 1]``, ``(1, S, S)``
    mask in ``{0, 1}`` (1 = paint) and the caption, resized to ``resolution`` when given."""

    def __init__(self, folder: str | Path, resolution: int | None = None) -> None:
        self.folder = Path(folder)
        self.records = read_metadata(self.folder)
        self.resolution = resolution

    def __len__(self) -> int:
        return len(self.records)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray, str]:
        """``(image (3, S, S) float32 in [-1, 1], mask (1, S, S) float32, caption)``."""
        record = self.records[index]
        try:
            image = Image.open(self.folder / record["file_name"]).convert("RGB")
            mask = Image.open(self.folder / record["mask"]).convert("L")
        except (OSError, KeyError) as error:
            raise InputError(self.folder / "metadata.jsonl", f"sample {index} cannot be read: {error}") from error
        if self.resolution is not None and image.size != (self.resolution, self.resolution):
            image = image.resize((self.resolution, self.resolution), Image.Resampling.BICUBIC)
            mask = mask.resize((self.resolution, self.resolution), Image.Resampling.NEAREST)
        pixels = np.asarray(image, np.float32).transpose(2, 0, 1) / 127.5 - 1.0
        paint = (np.asarray(mask, np.float32) > 127.0).astype(np.float32)[None]
        return pixels, paint, str(record["caption"])


def _base_components(base: Path, device: str, dtype: torch.dtype) -> dict[str, Any]:
    """Tokenizer, text encoder, VAE, UNet and a training noise scheduler from a pipeline folder."""
    diffusers = require("diffusers", backend="lora_train")
    transformers = require("transformers", backend="lora_train")
    if not (base / "model_index.json").is_file():
        raise InputError(base, "not a diffusers pipeline folder (no model_index.json)")
    unet_config = base / "unet" / "config.json"
    if not unet_config.is_file():
        raise InputError(base, "the pipeline has no unet/config.json")
    channels = json.loads(unet_config.read_text()).get("in_channels")
    if channels != 9:
        raise InputError(
            unet_config,
            f"the UNet takes {channels} input channels; LoRA inpainting training needs an inpainting model "
            "(9 channels: noisy latents, mask, masked-image latents), e.g. stable-diffusion-2-inpainting",
        )
    local = dict(local_files_only=True)
    return dict(
        tokenizer=transformers.AutoTokenizer.from_pretrained(base / "tokenizer", **local),
        text_encoder=transformers.CLIPTextModel.from_pretrained(base / "text_encoder", dtype=dtype, **local)
        .to(device)
        .eval(),
        vae=diffusers.AutoencoderKL.from_pretrained(base, subfolder="vae", torch_dtype=dtype, **local).to(device).eval(),
        unet=diffusers.UNet2DConditionModel.from_pretrained(base, subfolder="unet", torch_dtype=dtype, **local).to(device),
        scheduler=diffusers.DDPMScheduler.from_pretrained(base, subfolder="scheduler", **local),
    )


def train_lora(
    data: str | Path, base: str | Path, out: str | Path, settings: LoraTrainingSettings = LoraTrainingSettings()
) -> LoraTrainingResult:
    """Fine-tune a LoRA adapter on the inpainting UNet of ``base`` with the samples in ``data``.

    Args:
        data: a folder written by :func:`~scenecomplete.training.lora_data.generate_lora_dataset`.
        base: a diffusers inpainting pipeline folder (9-channel UNet).
        out: where the adapter is written (created).
        settings: hyper-parameters.

    Returns:
        The output folder and the per-step losses.
    """
    import torch

    peft = require("peft", backend="lora_train")
    from diffusers.training_utils import cast_training_params
    from diffusers.utils import convert_state_dict_to_diffusers

    started = time.perf_counter()
    base, out = Path(base), Path(out)
    device = resolve_device(settings.device)
    dtype = resolve_dtype(settings.dtype, device)
    samples = InpaintingSamples(data, settings.resolution)
    parts = _base_components(base, device, dtype)
    tokenizer, text_encoder, vae, unet, scheduler = (
        parts[k] for k in ("tokenizer", "text_encoder", "vae", "unet", "scheduler")
    )
    for module in (text_encoder, vae, unet):
        module.requires_grad_(False)
    lora_config = peft.LoraConfig(
        r=settings.rank,
        lora_alpha=settings.alpha,
        init_lora_weights="gaussian",
        target_modules=list(settings.target_modules),
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)  # the adapter's initial weights, without touching the caller's RNG
        unet.add_adapter(lora_config)
    cast_training_params(unet, dtype=torch.float32)  # the update is float32 even over float16 weights
    trained = [p for p in unet.parameters() if p.requires_grad]
    if not trained:
        raise InputError(base, f"no UNet module matches the LoRA targets {settings.target_modules}")
    optimiser = torch.optim.AdamW(trained, lr=settings.learning_rate, weight_decay=settings.weight_decay)
    generator = torch.Generator(device=device).manual_seed(settings.seed)
    order = np.random.default_rng(settings.seed)
    device_type = device.split(":")[0]
    autocast = torch.autocast(device_type=device_type, dtype=dtype, enabled=dtype != torch.float32)
    # float16 activations can underflow small gradients; the scaler keeps them representable.
    grad_scaler = torch.amp.GradScaler(device_type, enabled=dtype == torch.float16)
    unet.train()
    result = LoraTrainingResult(out=out)
    queue: list[int] = []
    for step in range(settings.steps):
        batch = _draw_batch(samples, queue, order, settings.batch_size)
        loss = _denoising_loss(parts, batch, generator, device, dtype, autocast)
        grad_scaler.scale(loss).backward()
        grad_scaler.unscale_(optimiser)
        torch.nn.utils.clip_grad_norm_(trained, settings.max_grad_norm)
        grad_scaler.step(optimiser)
        grad_scaler.update()
        optimiser.zero_grad(set_to_none=True)
        result.losses.append(float(loss.detach()))
        if settings.log_every and (step + 1) % settings.log_every == 0:
            recent = result.losses[-settings.log_every :]
            log.info("step %d/%d: loss %.4f", step + 1, settings.steps, float(np.mean(recent)))

    out.mkdir(parents=True, exist_ok=True)
    state = convert_state_dict_to_diffusers(peft.get_peft_model_state_dict(unet))
    pipeline_class = require("diffusers", backend="lora_train").StableDiffusionInpaintPipeline
    pipeline_class.save_lora_weights(
        out, unet_lora_layers=state, unet_lora_adapter_metadata=lora_config.to_dict(), safe_serialization=True
    )
    result.seconds = time.perf_counter() - started
    _write_record(out, settings, base, Path(data), len(samples), result)
    log.info("saved the LoRA adapter to %s (%s)", out, LORA_WEIGHT_NAME)
    return result


def _draw_batch(samples: "InpaintingSamples", queue: list[int], order: np.random.Generator, size: int) -> list:
    """``size`` samples in a shuffled order, shuffled again each time it runs out (``queue`` is
    consumed and refilled in place)."""
    batch = []
    for _ in range(size):
        if not queue:
            queue.extend(order.permutation(len(samples)))
        batch.append(samples.load(int(queue.pop())))
    return batch


def _denoising_loss(parts: dict[str, Any], batch: list, generator: Any, device: str, dtype: Any, autocast: Any) -> Any:
    """The inpainting UNet's denoising loss on one batch: the image and its masked copy encoded,
    noise added at random timesteps, the noise (or velocity) predicted from the 9-channel input."""
    import torch
    import torch.nn.functional as F

    tokenizer, text_encoder, vae, unet, scheduler = (
        parts[k] for k in ("tokenizer", "text_encoder", "vae", "unet", "scheduler")
    )
    scaling = vae.config.scaling_factor
    images = torch.from_numpy(np.stack([b[0] for b in batch])).to(device, dtype)
    masks = torch.from_numpy(np.stack([b[1] for b in batch])).to(device, dtype)
    captions = [b[2] for b in batch]
    with torch.no_grad():
        latents = vae.encode(images).latent_dist.sample(generator) * scaling
        masked = vae.encode(images * (masks < 0.5)).latent_dist.sample(generator) * scaling
        mask_latent = F.interpolate(masks, size=latents.shape[-2:])
        tokens = tokenizer(
            captions, padding="max_length", truncation=True, max_length=tokenizer.model_max_length, return_tensors="pt"
        ).input_ids.to(device)
        text = text_encoder(tokens)[0]
        noise = torch.randn(latents.shape, generator=generator, device=device, dtype=latents.dtype)
        timesteps = torch.randint(0, scheduler.config.num_train_timesteps, (len(batch),), generator=generator, device=device)
        noisy = scheduler.add_noise(latents, noise, timesteps)
        if scheduler.config.prediction_type == "v_prediction":
            target = scheduler.get_velocity(latents, noise, timesteps)
        else:
            target = noise
    with autocast:
        prediction = unet(torch.cat([noisy, mask_latent, masked], dim=1), timesteps, encoder_hidden_states=text).sample
    return F.mse_loss(prediction.float(), target.float())


def _write_record(
    out: Path, settings: LoraTrainingSettings, base: Path, data: Path, samples: int, result: LoraTrainingResult
) -> None:
    """``training.json``: the settings, the base and its digest, the data and the losses."""
    record = {
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(settings).items()},
        "base": str(base),
        "base_digest": weights_digest(base),
        "data": str(data),
        "samples": samples,
        "losses": result.losses,
        "seconds": result.seconds,
    }
    (out / "training.json").write_text(json.dumps(record, indent=2))


def main(argv: Sequence[str] | None = None) -> None:
    defaults = LoraTrainingSettings()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="Dataset folder written by lora_data.")
    parser.add_argument("--base", required=True, help="Diffusers inpainting pipeline folder (9-channel UNet).")
    parser.add_argument("--out", required=True, help="Output folder for the adapter.")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="Optimiser steps.")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="Samples per step.")
    parser.add_argument("--lr", type=float, default=defaults.learning_rate, help="AdamW learning rate.")
    parser.add_argument("--rank", type=int, default=defaults.rank, help="LoRA rank.")
    parser.add_argument("--alpha", type=float, default=defaults.alpha, help="LoRA alpha.")
    parser.add_argument("--resolution", type=int, default=None, help="Training image side (default: the dataset's).")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="Seed of every generator.")
    parser.add_argument("--device", default=defaults.device, help="auto, cpu, cuda, cuda:N.")
    parser.add_argument("--dtype", default=defaults.dtype, help="Frozen weights: auto, float32, float16, bfloat16.")
    parser.add_argument("--log-every", type=int, default=defaults.log_every, help="Log the loss every N steps.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    settings = LoraTrainingSettings(
        steps=args.steps,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        rank=args.rank,
        alpha=args.alpha,
        resolution=args.resolution,
        seed=args.seed,
        device=args.device,
        dtype=args.dtype,
        log_every=args.log_every,
    )
    result = train_lora(args.data, args.base, args.out, settings)
    print(f"adapter: {result.out / LORA_WEIGHT_NAME}  final loss {result.losses[-1]:.4f}  ({result.seconds:.0f} s)")


if __name__ == "__main__":
    main()
