"""Randomly initialised models of the foundation profile's real architectures, saved as weights folders.

Each ``random_*`` writes a folder that the backend's ordinary loading code reads as if it were
downloaded weights: ``tiny=True`` a few-thousand-parameter model for CPU tests and the smoke
check's ``--tiny`` mode, else the real model's size (Grounding DINO-T, SAM 2.1 Hiera-L, SD 2
inpainting, DINOv2-S), so load time, run time and GPU memory are the real ones. Their outputs are
noise: they test wiring and cost, never quality. Used by ``scripts/gpu_smoke.py`` and the tests.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Deterministic weight initialisation without leaving the process's generators changed."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def byte_level_clip_tokenizer(max_length: int = 77) -> Any:
    """A CLIP tokenizer whose vocabulary is the 256 byte symbols (each also as a word end) plus
    the start/end tokens: 514 ids, no merges. It tokenizes any text, so a random text encoder can
    be driven without downloading CLIP's 49k-token vocabulary."""
    from transformers import CLIPTokenizer
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    symbols = list(bytes_to_unicode().values())
    vocab = {symbol: i for i, symbol in enumerate(symbols)}
    vocab.update({symbol + "</w>": len(symbols) + i for i, symbol in enumerate(symbols)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=max_length)


def random_inpainting_pipeline(out: str | Path, *, tiny: bool, seed: int = 0, half: bool = False) -> Path:
    """Write a randomly initialised ``StableDiffusionInpaintPipeline`` folder to ``out``.

    Args:
        out: target folder (created).
        tiny: a few-thousand-parameter model (UNet 8/16 channels, 2x VAE) for CPU tests; else the
            Stable Diffusion 2 inpainting architecture (UNet 320-1280 channels with 9 input
            channels, OpenCLIP ViT-H text encoder of 23 layers, 8x VAE).
        seed: weight initialisation seed.
        half: save in float16 (halves the disk and load time of the full-size model).

    Returns:
        ``out`` as a Path; it loads with ``AutoPipelineForInpainting.from_pretrained``.
    """
    import torch
    from diffusers import DDIMScheduler, StableDiffusionInpaintPipeline
    from transformers import CLIPTextModel

    tokenizer = byte_level_clip_tokenizer(77)
    with _seeded(seed):
        unet, vae, text = _tiny_sd_parts() if tiny else _sd2_inpainting_parts()
        text.vocab_size = max(text.vocab_size, len(tokenizer))
        text.max_position_embeddings = max(text.max_position_embeddings, tokenizer.model_max_length)
        text.bos_token_id, text.eos_token_id = tokenizer.bos_token_id, tokenizer.eos_token_id
        text.pad_token_id = tokenizer.pad_token_id
        text_encoder = CLIPTextModel(text)
    scheduler = DDIMScheduler(
        beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False, steps_offset=1
    )
    pipe = StableDiffusionInpaintPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    if half:
        pipe = pipe.to(torch.float16)  # type: ignore[attr-defined]  # diffusers' lazy exports hide DiffusionPipeline's methods
    out = Path(out)
    pipe.save_pretrained(out, safe_serialization=True)  # type: ignore[attr-defined]  # as above
    return out


def _tiny_sd_parts() -> tuple[Any, Any, Any]:
    """A few-thousand-parameter inpainting UNet (9 input channels), 2x VAE and text encoder config."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig

    unet = UNet2DConditionModel(
        sample_size=16,
        in_channels=9,
        out_channels=4,
        block_out_channels=(8, 16),
        layers_per_block=1,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=16,
        attention_head_dim=2,
        norm_num_groups=4,
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        block_out_channels=(8, 16),
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        latent_channels=4,
        norm_num_groups=4,
        sample_size=32,
    )
    text = CLIPTextConfig(
        hidden_size=16, intermediate_size=32, num_attention_heads=2, num_hidden_layers=1, projection_dim=16
    )
    return unet, vae, text


def _sd2_inpainting_parts() -> tuple[Any, Any, Any]:
    """Stable Diffusion 2 inpainting's UNet and VAE and its OpenCLIP ViT-H text encoder config (23 layers)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig

    # stabilityai/stable-diffusion-2-inpainting's published configs.
    unet = UNet2DConditionModel(
        sample_size=64,
        in_channels=9,
        out_channels=4,
        block_out_channels=(320, 640, 1280, 1280),
        layers_per_block=2,
        down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        cross_attention_dim=1024,
        attention_head_dim=(5, 10, 20, 20),
        use_linear_projection=True,
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        block_out_channels=(128, 256, 512, 512),
        layers_per_block=2,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        latent_channels=4,
        sample_size=512,
    )
    text = CLIPTextConfig(
        hidden_size=1024,
        intermediate_size=4096,
        num_attention_heads=16,
        num_hidden_layers=23,
        projection_dim=512,
        hidden_act="gelu",
        max_position_embeddings=77,
        vocab_size=49408,
    )
    return unet, vae, text


_BERT_WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "?", "a", "red", "blue", "green", "box", "mug", "object"]


def _save_random(model_class: Any, config: Any, path: Path, seed: int, half: bool) -> None:
    import torch

    with _seeded(seed):
        model = model_class(config)
    if half:
        model = model.to(torch.float16)
    model.save_pretrained(path)


def random_grounding_dino(out: str | Path, *, tiny: bool, seed: int = 1, half: bool = False) -> Path:
    """A randomly initialised Grounding DINO folder (model and processor).

    Full size is grounding-dino-tiny's architecture (transformers' ``GroundingDinoConfig``
    defaults: Swin-T backbone, BERT-base text encoder, 900 queries, 6 + 6 layers). The tokenizer
    has a small word list instead of BERT's vocabulary (the embedding table keeps its real size).
    """
    from transformers import (  # type: ignore[attr-defined]  # BertTokenizerFast is exported lazily, unseen by the stub
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
        SwinConfig,
    )

    out = Path(out)
    tokenizer = BertTokenizerFast(vocab={word: i for i, word in enumerate(_BERT_WORDS)})
    if tiny:
        image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96})
        config = GroundingDinoConfig(
            backbone_config=SwinConfig(  # type: ignore[call-arg]  # out_features is a real argument, typed as _out_features
                embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=2, image_size=64,
                out_features=["stage2", "stage3", "stage4"],
            ),
            text_config=BertConfig(
                vocab_size=len(_BERT_WORDS), hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                intermediate_size=32, max_position_embeddings=64,
            ),
            num_queries=30, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32, d_model=32,
            encoder_attention_heads=2, decoder_attention_heads=2, num_feature_levels=3, encoder_n_points=1,
            decoder_n_points=1, max_text_len=32,
        )
    else:
        image_processor = GroundingDinoImageProcessorPil()  # shortest edge 800, longest 1333, as the real one
        config = GroundingDinoConfig()
    _save_random(GroundingDinoForObjectDetection, config, out, seed, half)
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(out)
    return out


def random_sam2(out: str | Path, *, tiny: bool, seed: int = 2, half: bool = False) -> Path:
    """A randomly initialised SAM 2 folder; full size is SAM 2.1 Hiera-L (1024 px input)."""
    import json

    from transformers import (
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2Model,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
    )

    out = Path(out)
    if tiny:
        backbone = Sam2HieraDetConfig(
            hidden_size=8, image_size=[64, 64], blocks_per_stage=[1, 1, 2, 1], embed_dim_per_stage=[8, 16, 32, 64],
            num_attention_heads_per_stage=[1, 1, 1, 1], window_size_per_stage=[4, 4, 2, 2], global_attention_blocks=[3],
            window_positional_embedding_background_size=[2, 2],
        )
        config = Sam2Config(
            vision_config=Sam2VisionConfig(
                backbone_config=backbone, backbone_channel_list=[64, 32, 16, 8],
                backbone_feature_sizes=[[16, 16], [8, 8], [4, 4]], fpn_hidden_size=32,
            ),
            prompt_encoder_config=Sam2PromptEncoderConfig(hidden_size=32, image_size=64, patch_size=16),
            mask_decoder_config=Sam2MaskDecoderConfig(hidden_size=32, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        )
        side = 64
    else:
        backbone = Sam2HieraDetConfig(
            hidden_size=144, num_attention_heads=2, image_size=[1024, 1024], blocks_per_stage=[2, 6, 36, 4],
            embed_dim_per_stage=[144, 288, 576, 1152], num_attention_heads_per_stage=[2, 4, 8, 16],
            window_size_per_stage=[8, 4, 16, 8], global_attention_blocks=[23, 33, 43],
            window_positional_embedding_background_size=[7, 7],
        )
        config = Sam2Config(vision_config=Sam2VisionConfig(backbone_config=backbone, backbone_channel_list=[1152, 576, 288, 144]))
        side = 1024
    _save_random(Sam2Model, config, out, seed, half)
    (out / "preprocessor_config.json").write_text(
        json.dumps({"image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225], "size": {"height": side, "width": side}})
    )
    return out


def random_dinov2(out: str | Path, *, tiny: bool, seed: int = 3, half: bool = False) -> Path:
    """A randomly initialised DINOv2 folder; full size is ViT-S/14 (dinov2-small)."""
    import json

    from transformers import Dinov2Config, Dinov2Model

    out = Path(out)
    if tiny:
        config = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32, patch_size=14, image_size=56)  # type: ignore[call-arg]  # a real argument the stub omits
    else:
        config = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4, patch_size=14, image_size=518)
    _save_random(Dinov2Model, config, out, seed, half)
    (out / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]}))
    return out
