"""Segment stage with Grounded SAM 2: Grounding DINO boxes from text prompts, SAM 2 masks in them.

The paper's recipe, through ``transformers``:

1. **Boxes**: one Grounding DINO call for all prompts, joined as ``"red box. blue mug."`` (the
   model attends within each phrase, so one call scores every prompt). A query's box score is
   its highest token probability over the prompts' tokens; it is kept above ``box_threshold``
   and assigned to the prompt whose tokens have the highest mean probability, if that mean is
   above ``text_threshold`` (upstream's thresholds: 0.3 and 0.25). Near-identical boxes are
   suppressed (``box_nms_iou``), and at most ``max_detections`` go on.
2. **Masks**: one SAM 2 call with every box as a prompt; low-resolution mask logits are
   upsampled to the frame and thresholded.
3. **Selection**: the paper's greedy, confidence-ordered selection of non-overlapping masks
   (:func:`~scenecomplete.stages.shared.select_non_overlapping`), shared with every segmenter.
4. **Table**: RANSAC plane of the frame's depth outside every candidate mask (dilated, to skip
   the mixed depth at object edges), oriented towards the camera.

Both models are loaded once per worker process and shared by every segmenter built with the
same weights, device and dtype (:func:`~scenecomplete.backends.foundation._common.load_once`).
Pre- and post-processing for SAM 2 are done here, with the mean/std its
``preprocessor_config.json`` names: transformers' ``Sam2ImageProcessor`` needs torchvision,
which this project does not require.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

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
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.plane import fit_plane_ransac, orient_plane
from scenecomplete.model import ObjectPrompt, RGBDFrame
from scenecomplete.stages.contracts import Segment, Segmentation
from scenecomplete.stages.shared import select_non_overlapping

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

BACKEND = "segment.grounded_sam2"


class GroundedSam2Config(TorchBackendConfig):
    """Grounding DINO + SAM 2 masks for the enumerated prompts (the paper's segmenter)."""

    stage: ClassVar[str] = "segment"
    name: ClassVar[str] = "grounded_sam2"
    version: ClassVar[str] = "1"
    weights: ClassVar[dict[str, Weights]] = {
        "grounding_dino_dir": Weights(
            "IDEA-Research/grounding-dino-tiny", "grounding-dino-tiny", "Grounding DINO", include=TRANSFORMERS_FILES
        ),
        "sam2_dir": Weights("facebook/sam2.1-hiera-large", "sam2.1-hiera-large", "SAM 2", include=TRANSFORMERS_FILES),
    }
    packages: ClassVar[tuple[str, ...]] = ("torch", "transformers")
    gpu_need_gib: ClassVar[float] = 4.0  # Grounding DINO-T (172 M) + SAM 2.1 Hiera-L (224 M), float16, 1280x720 frames

    grounding_dino_dir: str | None = Field(
        default=None,
        description="Local Grounding DINO folder (None: $SCENECOMPLETE_WEIGHTS_DIR/grounding-dino-tiny, or HF cache).",
    )
    sam2_dir: str | None = Field(
        default=None,
        description="Local SAM 2 folder (None: $SCENECOMPLETE_WEIGHTS_DIR/sam2.1-hiera-large or the HF cache).",
    )
    box_threshold: float = Field(default=0.3, ge=0, le=1, description="Keep a Grounding DINO box above this score.")
    text_threshold: float = Field(
        default=0.25, ge=0, le=1, description="A box's prompt must have a mean token probability above this."
    )
    box_nms_iou: float = Field(
        default=0.8, gt=0, le=1, description="Boxes overlapping a better one by more than this IoU are dropped."
    )
    max_detections: int = Field(
        default=50, ge=1, description="At most this many boxes (best first) are given to SAM 2."
    )
    multimask: bool = Field(
        default=False, description="Ask SAM 2 for three masks per box and keep the best (False: one mask, as upstream)."
    )
    mask_threshold: float = Field(default=0.0, description="SAM 2 mask logit threshold.")
    score: Literal["box", "box_x_mask"] = Field(
        default="box", description="Segment confidence: the box score, or the box score times SAM 2's predicted IoU."
    )
    duplicate_iou: float = Field(
        default=0.5, gt=0, le=1, description="Masks overlapping a kept one by more than this IoU are duplicates."
    )
    min_area: int = Field(default=50, ge=1, description="Masks with fewer pixels left after selection are dropped.")
    plane_threshold: float = Field(
        default=0.008, gt=0, description="RANSAC inlier distance to the table plane, metres."
    )
    plane_iterations: int = Field(default=300, ge=1, description="RANSAC plane hypotheses.")
    plane_below_penalty: float = Field(
        default=0.5, ge=0, description="RANSAC penalty per point behind a plane (prefers the support surface)."
    )
    min_plane_fraction: float = Field(
        default=0.15, ge=0, le=1, description="Share of the background depth pixels the table must hold to count."
    )
    mask_dilation: int = Field(default=3, ge=0, description="Pixels added around masks before fitting the table.")
    seed: int = Field(default=0, description="Seed of the RANSAC plane sampler.")

    def build(self) -> GroundedSam2Segmenter:
        return GroundedSam2Segmenter(self)


@dataclass(frozen=True)
class Detection:
    """One Grounding DINO box: ``(x0, y0, x1, y1)`` pixels (float), its score and its prompt's index."""

    box: tuple[float, float, float, float]
    score: float
    prompt_index: int


@dataclass(frozen=True, eq=False)
class _Models:
    processor: Any  # GroundingDinoProcessor
    detector: Any  # GroundingDinoForObjectDetection
    sam: Any  # Sam2Model
    sam_mean: torch.Tensor  # (1, 3, 1, 1)
    sam_std: torch.Tensor


class GroundedSam2Segmenter:
    """:class:`~scenecomplete.stages.contracts.Segmenter` over Grounding DINO and SAM 2."""

    def __init__(self, config: GroundedSam2Config) -> None:
        require("transformers", backend=BACKEND)
        require("torch", backend=BACKEND)
        self.config = config
        # Resolve everything that can be missing now, so a missing folder fails at build time.
        self.grounding_dino_dir = config.weights_path("grounding_dino_dir")
        self.sam2_dir = config.weights_path("sam2_dir")
        self.device = config.torch_device()
        self.dtype = config.torch_dtype()

    # ------------------------------------------------------------------------ models

    def _keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        where = (self.device, str(self.dtype))
        return ("grounding-dino", str(self.grounding_dino_dir), *where), ("sam2", str(self.sam2_dir), *where)

    def models(self) -> _Models:
        """Both models, loaded on first use (once per process) and reused."""
        dino_key, sam_key = self._keys()
        processor, detector = load_once(
            dino_key,
            self._load_grounding_dino,
            f"Grounding DINO from {self.grounding_dino_dir} on {self.device} ({self.dtype})",
        )
        sam, mean, std = load_once(
            sam_key, self._load_sam2, f"SAM 2 from {self.sam2_dir} on {self.device} ({self.dtype})"
        )
        return _Models(processor, detector, sam, mean, std)

    def _load_grounding_dino(self) -> tuple[Any, Any]:
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        path = self.grounding_dino_dir
        try:
            processor = AutoProcessor.from_pretrained(path, local_files_only=True)
            model = GroundingDinoForObjectDetection.from_pretrained(path, dtype=self.dtype, local_files_only=True)
        except (OSError, ValueError) as error:
            raise BackendUnavailable(f"Grounding DINO weights in {path} could not be loaded: {error}") from error
        return processor, model.to(self.device).eval()  # type: ignore[arg-type]  # transformers types to() as taking a model

    def _load_sam2(self) -> tuple[Any, torch.Tensor, torch.Tensor]:
        import torch
        from transformers import Sam2Model

        path = self.sam2_dir
        try:
            model = Sam2Model.from_pretrained(path, dtype=self.dtype, local_files_only=True)
        except (OSError, ValueError) as error:
            raise BackendUnavailable(f"SAM 2 weights in {path} could not be loaded: {error}") from error
        mean, std = image_normalisation(path)
        shape = (1, 3, 1, 1)
        return (
            model.to(self.device).eval(),  # type: ignore[arg-type]  # transformers types to() as taking a model
            torch.tensor(mean, dtype=self.dtype, device=self.device).view(shape),
            torch.tensor(std, dtype=self.dtype, device=self.device).view(shape),
        )

    def release(self) -> int:
        """Drop this segmenter's models from the process cache and free their GPU memory."""
        keys = set(self._keys())
        return release(lambda key: key in keys)

    # ------------------------------------------------------------------------ stage

    def segment(self, frame: RGBDFrame, prompts: Sequence[ObjectPrompt]) -> Segmentation:
        """Non-overlapping visible masks, one per object, and the table plane.

        Returns segments best score first; each mask is ``(H, W)`` bool at the frame's size and
        the masks are pairwise disjoint.
        """
        prompts = list(prompts)
        detections = self.detect(frame.rgb, [p.text for p in prompts]) if prompts else []
        if detections:
            masks, mask_scores = self.masks(frame.rgb, [d.box for d in detections])
        else:
            masks, mask_scores = np.zeros((0, *frame.shape), bool), np.zeros(0)
        candidates = []
        for detection, mask, mask_score in zip(detections, masks, mask_scores, strict=True):
            score = detection.score * (float(np.clip(mask_score, 0, 1)) if self.config.score == "box_x_mask" else 1.0)
            candidates.append(
                Segment(mask=mask, prompt=prompts[detection.prompt_index], score=float(np.clip(score, 0, 1)))
            )
        selected = select_non_overlapping(
            candidates, duplicate_iou=self.config.duplicate_iou, min_area=self.config.min_area
        )
        plane, plane_note = self.table_plane(frame, masks)
        message = (
            f"{len(prompts)} prompt(s), {len(detections)} box(es), {len(selected)} object(s) after selection; "
            f"{plane_note}"
        )
        log.info("%s: %s", frame.scene_id, message)
        return Segmentation(segments=selected, table_plane=plane, message=message)

    def detect(self, rgb: np.ndarray, prompts: Sequence[str]) -> list[Detection]:
        """Grounding DINO boxes for ``prompts`` in an ``(H, W, 3)`` uint8 image, best first."""
        import torch
        from PIL import Image

        models = self.models()
        phrases = [_phrase(text) for text in prompts]
        height, width = rgb.shape[:2]
        detections: list[Detection] = []
        for group in _prompt_groups(phrases, models.processor.tokenizer, models.detector.config.max_text_len):
            text = ". ".join(phrases[i] for i in group) + "."
            inputs = models.processor(images=Image.fromarray(rgb), text=text, return_tensors="pt").to(self.device)
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
            # no_grad, not inference_mode: Swin caches index tensors on first use, and inference
            # tensors cached there break every later call made outside inference mode.
            with torch.no_grad():
                outputs = models.detector(**inputs)
            input_ids = inputs["input_ids"][0]
            spans = _phrase_spans(input_ids.tolist(), models.processor.tokenizer)
            if len(spans) != len(group):
                raise RuntimeError(f"Grounding DINO tokenised {len(group)} prompts into {len(spans)} phrases: {text!r}")
            probs = torch.sigmoid(outputs.logits[0, :, : len(input_ids)].float())  # (Q, L)
            peak = torch.stack([probs[:, span].max(dim=1).values for span in spans], dim=1)  # (Q, K)
            mean = torch.stack([probs[:, span].mean(dim=1) for span in spans], dim=1)  # (Q, K)
            box_score = peak.max(dim=1).values
            best_prompt_score, best_prompt = mean.max(dim=1)
            keep = (box_score > self.config.box_threshold) & (best_prompt_score > self.config.text_threshold)
            # (cx, cy, w, h) relative to the image -> (x0, y0, x1, y1) pixels, clipped.
            cx, cy, w, h = outputs.pred_boxes[0].float().unbind(-1)
            boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)
            size = torch.tensor([width, height, width, height], dtype=boxes.dtype, device=boxes.device)
            boxes = (boxes * size).clamp(min=torch.zeros_like(size), max=size)
            for q in torch.nonzero(keep).flatten().tolist():
                x0, y0, x1, y1 = boxes[q].tolist()
                if x1 - x0 >= 1 and y1 - y0 >= 1:
                    detections.append(Detection((x0, y0, x1, y1), float(box_score[q]), group[int(best_prompt[q])]))
        detections.sort(key=lambda d: -d.score)
        return _suppress(detections, self.config.box_nms_iou)[: self.config.max_detections]

    def masks(
        self, rgb: np.ndarray, boxes: Sequence[tuple[float, float, float, float]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """SAM 2 masks for pixel boxes in an ``(H, W, 3)`` uint8 image.

        Returns ``(K, H, W)`` bool masks and ``(K,)`` predicted IoUs, one per box.
        """
        import torch
        import torch.nn.functional as F

        models = self.models()
        height, width = rgb.shape[:2]
        side = _as_pair(models.sam.config.vision_config.backbone_config.image_size)
        target = _as_pair(models.sam.config.prompt_encoder_config.image_size)
        # np.array copies: frames are read-only, and torch wants writable memory.
        image = torch.from_numpy(np.array(rgb)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        image = F.interpolate(image, size=side, mode="bilinear", align_corners=False, antialias=True)
        pixels = (image.to(self.dtype) - models.sam_mean) / models.sam_std
        # Boxes go to the prompt encoder's frame: the image resized (not padded) to its size.
        scale = torch.tensor([target[1] / width, target[0] / height] * 2, device=self.device)
        input_boxes = (torch.tensor(boxes, dtype=torch.float32, device=self.device) * scale)[None].to(self.dtype)
        with torch.no_grad():
            outputs = models.sam(pixel_values=pixels, input_boxes=input_boxes, multimask_output=self.config.multimask)
        logits = outputs.pred_masks[0]  # (K, M, h, w)
        ious = outputs.iou_scores[0].float()  # (K, M)
        best = ious.argmax(dim=1)
        chosen = logits[torch.arange(len(boxes), device=logits.device), best]  # (K, h, w)
        found = np.zeros((len(boxes), height, width), bool)
        for start in range(0, len(boxes), 8):  # full-frame float masks for 50 boxes would be large
            part = F.interpolate(
                chosen[start : start + 8, None].float(), size=(height, width), mode="bilinear", align_corners=False
            )
            found[start : start + 8] = (part[:, 0] > self.config.mask_threshold).cpu().numpy()
        return found, ious[torch.arange(len(boxes), device=ious.device), best].cpu().numpy().astype(np.float64)

    def table_plane(self, frame: RGBDFrame, masks: np.ndarray) -> tuple[np.ndarray | None, str]:
        """The table plane from depth outside every ``(K, H, W)`` candidate mask, or None with why."""
        import cv2

        background = frame.valid_depth.copy()
        if len(masks):
            objects = np.any(masks, axis=0).astype(np.uint8)
            if self.config.mask_dilation:
                size = 2 * self.config.mask_dilation + 1
                objects = cv2.dilate(objects, np.ones((size, size), np.uint8))
            background &= ~objects.astype(bool)
        points = backproject(frame.depth, frame.intrinsics, background)
        if len(points) < 100:
            return None, f"no table plane: only {len(points)} background pixels have depth"
        fit = fit_plane_ransac(
            points,
            np.random.default_rng(self.config.seed),
            threshold=self.config.plane_threshold,
            iterations=self.config.plane_iterations,
            below_penalty=self.config.plane_below_penalty,
        )
        fraction = fit.inlier_count / len(points)
        if fraction < self.config.min_plane_fraction:
            return None, f"no table plane: the largest plane holds {fraction:.0%} of the background depth pixels"
        return orient_plane(fit.plane), f"table plane holds {fraction:.0%} of the background depth pixels"


# ---------------------------------------------------------------------------- helpers


def _phrase(text: str) -> str:
    # Grounding DINO splits phrases at "." and "?" (and lower-cases them): inside a prompt they
    # would split it.
    cleaned = " ".join(text.replace(".", " ").replace("?", " ").lower().split())
    return cleaned or "object"


def _prompt_groups(phrases: Sequence[str], tokenizer: Any, max_tokens: int) -> list[list[int]]:
    """Indices of ``phrases`` grouped so each group's joined text fits the text encoder.

    Normally one group (one model call); a very long prompt list is split rather than truncated
    (truncation would silently drop the last prompts).
    """
    groups: list[list[int]] = [[]]
    used = 2  # [CLS] and [SEP]
    for index, phrase in enumerate(phrases):
        cost = len(tokenizer(phrase, add_special_tokens=False)["input_ids"]) + 1  # the "."
        if groups[-1] and used + cost > max_tokens:
            groups.append([])
            used = 2
        groups[-1].append(index)
        used += cost
    return groups


def _phrase_spans(input_ids: list[int], tokenizer: Any) -> list[list[int]]:
    """Token positions of each phrase: the runs between special tokens and "." separators."""
    separators = {
        tokenizer.cls_token_id,
        tokenizer.sep_token_id,
        tokenizer.pad_token_id,
        tokenizer.convert_tokens_to_ids("."),
    }
    spans: list[list[int]] = []
    current: list[int] = []
    for position, token in enumerate(input_ids):
        if token in separators:
            if current:
                spans.append(current)
            current = []
        else:
            current.append(position)
    if current:
        spans.append(current)
    return spans


def _suppress(detections: list[Detection], iou: float) -> list[Detection]:
    """Greedy non-maximum suppression of score-sorted boxes (class-agnostic: a box is an object)."""
    kept: list[Detection] = []
    for detection in detections:
        if all(_box_iou(detection.box, other.box) <= iou for other in kept):
            kept.append(detection)
    return kept


def _box_iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _as_pair(size: int | Sequence[int]) -> tuple[int, int]:
    return (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))
