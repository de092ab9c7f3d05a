"""GPU smoke test of the `foundation` backends: load time, run time and peak GPU memory per stage.

Every foundation backend is built from its config and run once on a small synthetic tabletop
scene (two boxes, one hiding part of the other). Where real weights are configured (the usual
``$SCENECOMPLETE_WEIGHTS_DIR`` layout or explicit ``--weights`` folders), they are used; where
they are absent, a **randomly initialised model of the real size** is written to a temporary
folder first and loaded through the backend's ordinary loading code, so the timings and memory
are those of the real architecture (the outputs are noise, which is fine for a smoke test):

| stage | backend | random stand-in (full size) |
|---|---|---|
| segment | grounded_sam2 | Grounding DINO (Swin-T + BERT-base, grounding-dino-tiny's config) and SAM 2 (Hiera-L) |
| inpaint | diffusion | Stable Diffusion 2 inpainting (UNet 865M, OpenCLIP-H text encoder, VAE) |
| scale | dinov2 | DINOv2 ViT-S/14 |
| generate | instantmesh, hunyuan3d | none: they need their code installed (see docs/foundation.md); measured only when it and their weights are there |
| register | foundationpose | none: needs its clone, compiled extensions and weights; measured only when present |

The enumerate stage's VLM is an HTTP service, not a local model; it is not part of the smoke.

Usage::

    python scripts/gpu_smoke.py                      # on a GPU machine: full-size models, Markdown table
    python scripts/gpu_smoke.py --device cpu --tiny  # anywhere: tiny random models, < 60 s on 2 cores
    python scripts/gpu_smoke.py --only inpaint --out smoke.md

A stage whose backend cannot run (a package, clone or weights missing) is a row saying why; it
does not stop the others. The exit status is 0 when every stage that could run ran, 1 otherwise.

The random-model builders (``random_*``) are also what the unit tests use to exercise the real
loading code paths on CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("gpu_smoke")

# ---------------------------------------------------------------------------- random models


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
    from diffusers import (
        AutoencoderKL,
        DDIMScheduler,
        StableDiffusionInpaintPipeline,
        UNet2DConditionModel,
    )
    from transformers import CLIPTextConfig, CLIPTextModel

    tokenizer = byte_level_clip_tokenizer(77)
    with _seeded(seed):
        if tiny:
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
        else:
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
        pipe = pipe.to(torch.float16)
    out = Path(out)
    pipe.save_pretrained(out, safe_serialization=True)
    return out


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
    from transformers import (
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
            backbone_config=SwinConfig(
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
        config = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32, patch_size=14, image_size=56)
    else:
        config = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4, patch_size=14, image_size=518)
    _save_random(Dinov2Model, config, out, seed, half)
    (out / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225]}))
    return out


# ---------------------------------------------------------------------------- the scene


@dataclasses.dataclass(frozen=True)
class SmokeScene:
    """A rendered tabletop with two boxes, the red one (0) partly hidden by the blue one (1)."""

    frame: Any  # RGBDFrame
    masks: np.ndarray  # (2, H, W) visible
    amodal: np.ndarray  # (2, H, W)
    meshes: tuple  # object-frame trimeshes, metres
    poses: tuple  # (4, 4) camera-from-object
    table_plane: np.ndarray
    prompts: tuple[str, ...] = ("red box", "blue box")


def smoke_scene(tiny: bool) -> SmokeScene:
    """Render the scene at 640x480 (a D435's colour camera) or 128x96 for ``--tiny``."""
    import trimesh

    from scenecomplete.geometry.render import render_meshes
    from scenecomplete.geometry.transforms import look_at, rigid_inverse
    from scenecomplete.model import CameraIntrinsics, RGBDFrame

    width, height = (128, 96) if tiny else (640, 480)
    focal = 615.0 * width / 640
    camera = CameraIntrinsics(fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
    camera_from_world = rigid_inverse(look_at([0.0, -0.45, 0.45], [0.0, 0.0, 0.04]))
    table = trimesh.creation.box((1.5, 1.5, 0.02))
    table.visual.face_colors = (170, 150, 120, 255)
    red = trimesh.creation.box((0.08, 0.06, 0.12))
    red.visual.face_colors = (200, 40, 40, 255)
    blue = trimesh.creation.box((0.12, 0.04, 0.07))
    blue.visual.face_colors = (40, 80, 200, 255)

    def placed(x: float, y: float, z: float) -> np.ndarray:
        world = np.eye(4)
        world[:3, 3] = (x, y, z)
        return camera_from_world @ world

    poses = (placed(0.0, 0.03, 0.06), placed(0.03, -0.05, 0.035))
    render = render_meshes([table, red, blue], camera, [placed(0, 0, -0.01), *poses])
    masks = np.stack([render.instance == 1, render.instance == 2])
    amodal = np.stack([render_meshes([m], camera, [p]).mask for m, p in zip((red, blue), poses)])
    depth = render.depth.astype(np.float32)
    normal = camera_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    plane = np.append(normal, -normal @ camera_from_world[:3, 3])
    frame = RGBDFrame("gpu-smoke", render.rgb, depth, camera)
    return SmokeScene(frame, masks, amodal, (red, blue), poses, plane)


def _generation_input(scene: SmokeScene, index: int = 0) -> Any:
    from scenecomplete.stages.contracts import AmodalView, GenerationInput, SceneContext
    from scenecomplete.stages.shared import bounding_box, lift_mask

    frame = scene.frame
    amodal_mask = scene.amodal[index]
    rgb = np.full_like(frame.rgb, 255)
    rgb[amodal_mask] = frame.rgb[amodal_mask]  # the occluded part shows the occluder's colour: fine here
    context = SceneContext(frame=frame, table_plane=scene.table_plane, masks=scene.masks)
    view = AmodalView(mask=amodal_mask, rgb=rgb, crop=bounding_box(amodal_mask))
    points = lift_mask(frame.depth, frame.intrinsics, scene.masks[index])
    return GenerationInput(object_index=index, context=context, amodal=view, points=points)


def view_agreement(shape: Any, amodal: Any, foreground_ratio: float = 0.85) -> float:
    """IoU of the generated mesh's silhouette in its default view with the input's silhouette,
    both cropped to their boxes and framed alike: a check, on real weights, that the default
    view's convention is right (a mirrored or side view of an asymmetric object scores low)."""
    import cv2

    from scenecomplete.backends.foundation.image_to_3d import object_image
    from scenecomplete.geometry.render import render_mesh
    from scenecomplete.stages.contracts import AmodalView

    render = render_mesh(shape.mesh, shape.view_intrinsics, shape.view_pose.as_matrix())
    if not render.mask.any():
        return 0.0
    size = 256
    seen = render.rgb.copy()
    seen[~render.mask] = 255
    framed_render = object_image(AmodalView(render.mask, seen, (0, 0, 1, 1)), size, foreground_ratio)[..., 3] > 127
    framed_input = object_image(amodal, size, foreground_ratio)[..., 3] > 127
    framed_render = cv2.resize(framed_render.astype(np.uint8), (size, size)).astype(bool)
    union = (framed_render | framed_input).sum()
    return float((framed_render & framed_input).sum() / union) if union else 0.0


# ---------------------------------------------------------------------------- measuring


@dataclasses.dataclass
class StageResult:
    """One row of the report."""

    stage: str
    backend: str
    weights: str = ""
    load_s: float | None = None
    run_s: float | None = None
    peak_gib: float | None = None
    held_after_release_gib: float | None = None
    status: str = "ok"
    note: str = ""

    @property
    def ran(self) -> bool:
        return self.status == "ok"


class _Gpu:
    """Peak-memory and synchronisation helpers that do nothing off CUDA."""

    def __init__(self, device: str) -> None:
        import torch

        self.torch = torch
        self.cuda = device.startswith("cuda") and torch.cuda.is_available()

    def reset(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize()
            self.torch.cuda.reset_peak_memory_stats()

    def sync(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize()

    def peak_gib(self) -> float | None:
        return self.torch.cuda.max_memory_allocated() / 2**30 if self.cuda else None

    def held_gib(self) -> float | None:
        return self.torch.cuda.memory_allocated() / 2**30 if self.cuda else None


def _weights(config_class: Any, field: str, builder: Callable[..., Path], scratch: Path, tiny: bool, half: bool) -> tuple[str, str]:
    """The configured weights folder for ``field``, else a random model of the real size."""
    from scenecomplete.errors import BackendUnavailable

    if not tiny:
        try:
            return str(config_class().weights_path(field)), "real"
        except BackendUnavailable:
            pass
    started = time.perf_counter()
    path = builder(scratch / field, tiny=tiny, half=half)
    log.info("wrote a random %s model for %s.%s in %.1f s", "tiny" if tiny else "full-size", config_class.__name__, field, time.perf_counter() - started)
    return str(path), "random tiny" if tiny else "random full-size"


def measure(
    stage: str,
    backend: str,
    device: str,
    make_config: Callable[[], tuple[Any, str]],
    load: Callable[[Any], Any],
    run: Callable[[Any], Any],
) -> StageResult:
    """Build, load and run one backend; time each part and read the GPU's peak memory."""
    from scenecomplete.backends.foundation import _common
    from scenecomplete.errors import BackendUnavailable, SceneCompleteError

    gpu = _Gpu(device)
    result = StageResult(stage, backend)
    try:
        config, result.weights = make_config()
        gpu.reset()
        started = time.perf_counter()
        built = config.build()
        load(built)
        gpu.sync()
        result.load_s = time.perf_counter() - started
        started = time.perf_counter()
        try:
            outcome = run(built)
            result.note = str(outcome)
        except SceneCompleteError as error:  # ran, but random weights give nothing to use
            result.note = f"no result: {type(error).__name__}: {error}"[:160]
        gpu.sync()
        result.run_s = time.perf_counter() - started
        result.peak_gib = gpu.peak_gib()
        releaser = getattr(built, "release", None)
        if callable(releaser):
            releaser()
        del built
        _common.empty_device_cache()
        result.held_after_release_gib = gpu.held_gib()
    except BackendUnavailable as error:
        result.status, result.note, result.weights = "unavailable", str(error), ""
    except Exception as error:  # noqa: BLE001 - a smoke test reports every failure and goes on
        result.status, result.note = "failed", f"{type(error).__name__}: {error}"
        log.debug("%s.%s failed:\n%s", stage, backend, traceback.format_exc())
    return result


def run_smoke(device: str, tiny: bool, only: set[str] | None = None, scratch: Path | None = None) -> list[StageResult]:
    """Run every foundation backend once on the smoke scene; one :class:`StageResult` each."""
    from scenecomplete.backends.foundation._common import resolve_device
    from scenecomplete.backends.foundation.dino_scale import Dinov2ScaleConfig
    from scenecomplete.backends.foundation.foundationpose import FoundationPoseConfig
    from scenecomplete.backends.foundation.grounded_sam import GroundedSam2Config
    from scenecomplete.backends.foundation.image_to_3d import (
        Hunyuan3DConfig,
        InstantMeshConfig,
    )
    from scenecomplete.backends.foundation.inpaint import (
        DiffusionInpaintConfig,
        load_pipeline,
    )
    from scenecomplete.model import ObjectPrompt, Pose
    from scenecomplete.stages.contracts import GeneratedShape, SceneContext

    device = resolve_device(device)
    half = device.startswith("cuda")
    scene = smoke_scene(tiny)
    request = _generation_input(scene)
    context = SceneContext(frame=scene.frame, table_plane=scene.table_plane, masks=scene.masks)
    with contextlib.ExitStack() as stack:
        if scratch is None:
            scratch = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="gpu-smoke-")))
        results = []

        def wanted(stage: str) -> bool:
            return only is None or stage in only

        if wanted("segment"):

            def segment_config() -> tuple[Any, str]:
                dino, kind = _weights(GroundedSam2Config, "grounding_dino_dir", random_grounding_dino, scratch, tiny, half)
                sam, kind2 = _weights(GroundedSam2Config, "sam2_dir", random_sam2, scratch, tiny, half)
                return GroundedSam2Config(grounding_dino_dir=dino, sam2_dir=sam, device=device), ", ".join(sorted({kind, kind2}))

            results.append(
                measure(
                    "segment", "grounded_sam2", device, segment_config, lambda b: b.models(),
                    lambda b: f"{len(b.segment(scene.frame, [ObjectPrompt(text=t) for t in scene.prompts]).segments)} segments",
                )
            )
        if wanted("inpaint"):

            def inpaint_config() -> tuple[Any, str]:
                model, kind = _weights(DiffusionInpaintConfig, "model_dir", random_inpainting_pipeline, scratch, tiny, half)
                extra = dict(resolution=32, steps=2) if tiny else {}
                return DiffusionInpaintConfig(model_dir=model, device=device, **extra), kind

            results.append(
                measure(
                    "inpaint", "diffusion", device, inpaint_config, lambda b: load_pipeline(b.config),
                    lambda b: f"amodal {int(b.inpaint(context, 0, seed=0).mask.sum())} px from visible {int(scene.masks[0].sum())} px",
                )
            )
        if wanted("scale"):

            def scale_config() -> tuple[Any, str]:
                path, kind = _weights(Dinov2ScaleConfig, "dinov2_dir", random_dinov2, scratch, tiny, half)
                extra = dict(resolution=56) if tiny else {}
                return Dinov2ScaleConfig(dinov2_dir=path, device=device, **extra), kind

            # The red box at 5x its size, seen from where the camera is: the true scale is 0.2.
            view = scene.poses[0].copy()
            view[:3, 3] *= 5.0
            shape = GeneratedShape(
                mesh=scene.meshes[0].copy().apply_scale(5.0), view_pose=Pose.from_matrix(view),
                view_intrinsics=scene.frame.intrinsics, metric=False,
            )
            results.append(
                measure("scale", "dinov2", device, scale_config, lambda b: b.model(), lambda b: f"scale {b.scale(request, shape):.3f} (true 0.200)")
            )
        if wanted("generate"):
            for config_class, name in ((InstantMeshConfig, "instantmesh"), (Hunyuan3DConfig, "hunyuan3d")):
                results.append(
                    measure(
                        "generate", name, device, lambda c=config_class: (c(device=device), "real"), lambda b: b.models(),
                        lambda b: _describe_shape(b.generate(request, seed=0), request.amodal),
                    )
                )
        if wanted("register"):
            initial = Pose.from_matrix(scene.poses[0])
            results.append(
                measure(
                    "register", "foundationpose", device, lambda: (FoundationPoseConfig(device=device), "real"),
                    lambda b: b.networks(),
                    lambda b: f"fitness {b.register(request, scene.meshes[0], initial).fitness:.2f}",
                )
            )
    return results


def _describe_shape(shape: Any, amodal: Any) -> str:
    return (
        f"{len(shape.mesh.faces)} faces, watertight {shape.mesh.is_watertight}, "
        f"default-view silhouette IoU {view_agreement(shape, amodal):.2f}"
    )


def markdown(results: list[StageResult], device: str, tiny: bool) -> str:
    """The report: one table row per backend, then the notes of the rows that did not run."""
    import platform

    import torch

    gpu = torch.cuda.get_device_name(0) if device.startswith("cuda") and torch.cuda.is_available() else "none"

    def number(value: float | None, digits: int = 2) -> str:
        return "—" if value is None else f"{value:.{digits}f}"

    lines = [
        f"GPU smoke test: device `{device}` ({gpu}), {'tiny' if tiny else 'full-size'} models, torch {torch.__version__}, "
        f"Python {platform.python_version()}",
        "",
        "| stage | backend | weights | load s | run s | peak GPU GiB | GPU GiB held after release | status | result |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        note = r.note if r.ran else "see below"
        lines.append(
            f"| {r.stage} | {r.backend} | {r.weights or '—'} | {number(r.load_s, 1)} | {number(r.run_s, 2)} | "
            f"{number(r.peak_gib)} | {number(r.held_after_release_gib)} | {r.status} | {note.replace('|', '/')} |"
        )
    skipped = [r for r in results if not r.ran]
    if skipped:
        lines += ["", "Not run:", ""]
        lines += [f"- `{r.stage}.{r.backend}` ({r.status}): {r.note}" for r in skipped]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run every foundation backend once and report time and GPU memory.")
    parser.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda, cuda:N")
    parser.add_argument("--tiny", action="store_true", help="Tiny random models (for a CPU check of the wiring).")
    parser.add_argument("--only", nargs="*", default=None, help="Stages to run (segment inpaint scale generate register).")
    parser.add_argument("--out", default=None, help="Also write the Markdown report to this file.")
    parser.add_argument("--verbose", action="store_true", help="Log model loading and failures' tracebacks.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    from scenecomplete.backends.foundation._common import resolve_device

    device = resolve_device(args.device)
    started = time.perf_counter()
    results = run_smoke(device, args.tiny, set(args.only) if args.only else None)
    report = markdown(results, device, args.tiny) + f"\nTotal {time.perf_counter() - started:.1f} s.\n"
    print(report)
    if args.out:
        Path(args.out).write_text(report)
    # A backend that is not set up here is reported, not an error; one that broke is.
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
