"""Grounded SAM 2 wiring on tiny random models: pre-processing, both model calls, post-processing."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.grounded_sam import (
    GroundedSam2Config,
    GroundedSam2Segmenter,
    _phrase_spans,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.geometry.plane import plane_angle_deg
from scenecomplete.model import ObjectPrompt
from scenecomplete.stages.contracts import Segmentation, Segmenter
from scenecomplete.stages.registry import load_backend_config

pytest.importorskip("transformers")

PROMPTS = [ObjectPrompt(text="red box"), ObjectPrompt(text="blue mug"), ObjectPrompt(text="green bowl")]


@pytest.fixture
def config(tiny_grounding_dino_dir, tiny_sam2_dir, test_device) -> GroundedSam2Config:
    # Random weights score every box near 0.5: zero thresholds let boxes through to SAM 2.
    return GroundedSam2Config(
        grounding_dino_dir=str(tiny_grounding_dino_dir),
        sam2_dir=str(tiny_sam2_dir),
        device=test_device,
        box_threshold=0.0,
        text_threshold=0.0,
        max_detections=8,  # random boxes: a few are enough to exercise SAM 2 and the selection
        min_area=1,
    )


def test_registered_under_the_segment_stage(config):
    loaded = load_backend_config("segment", {"backend": "grounded_sam2", **config.model_dump()})
    assert loaded == config
    assert (GroundedSam2Config.stage, GroundedSam2Config.name) == ("segment", "grounded_sam2")


def test_segments_end_to_end_into_disjoint_full_size_masks(config, tabletop_frame):
    segmenter = config.build()
    assert isinstance(segmenter, Segmenter)
    result = segmenter.segment(tabletop_frame, PROMPTS)
    assert isinstance(result, Segmentation)
    assert len(result.segments) > 1, result.message  # random masks overlap: selection has work to do
    for segment in result.segments:
        assert segment.mask.shape == tabletop_frame.shape and segment.mask.dtype == bool
        assert segment.prompt in PROMPTS
        assert 0.0 <= segment.score <= 1.0
    scores = [s.score for s in result.segments]
    assert scores == sorted(scores, reverse=True)
    stacked = np.stack([s.mask for s in result.segments]).astype(int)
    assert stacked.sum(axis=0).max() <= 1  # pairwise disjoint
    assert "prompt(s)" in result.message and "box(es)" in result.message


def test_detections_are_boxes_in_the_frame_with_prompt_indices(config, tabletop_frame):
    detections = config.build().detect(tabletop_frame.rgb, [p.text for p in PROMPTS])
    assert 0 < len(detections) <= config.max_detections
    height, width = tabletop_frame.shape
    for detection in detections:
        x0, y0, x1, y1 = detection.box
        assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height
        assert detection.prompt_index in range(len(PROMPTS))


def test_sam2_gives_one_mask_per_box(config, tabletop_frame):
    segmenter = config.model_copy(update={"multimask": True}).build()
    masks, ious = segmenter.masks(tabletop_frame.rgb, [(20.0, 30.0, 50.0, 70.0), (75.0, 25.0, 110.0, 60.0)])
    assert masks.shape == (2, *tabletop_frame.shape) and masks.dtype == bool
    assert ious.shape == (2,)


def test_thresholds_filter_the_boxes(config, tabletop_frame):
    strict = config.model_copy(update={"box_threshold": 1.0}).build()
    result = strict.segment(tabletop_frame, PROMPTS)
    assert result.segments == [] and "0 box(es)" in result.message


def test_no_prompts_gives_no_segments_but_still_the_table(config, tabletop_frame):
    result = config.build().segment(tabletop_frame, [])
    assert result.segments == []
    assert result.table_plane is not None


def test_table_plane_is_fitted_outside_the_masks_and_faces_the_camera(config, tabletop_frame, table_plane):
    boxes = np.zeros((2, *tabletop_frame.shape), bool)
    boxes[0, 30:70, 20:50] = True
    boxes[1, 25:60, 75:110] = True
    plane, note = config.build().table_plane(tabletop_frame, boxes)
    assert plane is not None, note
    assert plane_angle_deg(plane, table_plane) < 1 and abs(plane[3] - table_plane[3]) < 0.003
    assert plane[3] > 0  # the camera (origin) is on the normal's side


def test_no_table_when_the_masks_cover_the_frame(config, tabletop_frame):
    everything = np.ones((1, *tabletop_frame.shape), bool)
    plane, note = config.build().table_plane(tabletop_frame, everything)
    assert plane is None and "no table plane" in note


def test_models_load_once_for_two_calls_and_two_segmenters(config, tabletop_frame, monkeypatch):
    _common.release()
    loads = {"dino": 0, "sam": 0}
    dino_loader, sam_loader = GroundedSam2Segmenter._load_grounding_dino, GroundedSam2Segmenter._load_sam2

    def count_dino(self):
        loads["dino"] += 1
        return dino_loader(self)

    def count_sam(self):
        loads["sam"] += 1
        return sam_loader(self)

    monkeypatch.setattr(GroundedSam2Segmenter, "_load_grounding_dino", count_dino)
    monkeypatch.setattr(GroundedSam2Segmenter, "_load_sam2", count_sam)
    first = config.build()
    first.segment(tabletop_frame, PROMPTS)
    first.segment(tabletop_frame, PROMPTS[:1])
    config.model_copy(update={"box_threshold": 0.1}).build().segment(tabletop_frame, PROMPTS)
    assert loads == {"dino": 1, "sam": 1}
    assert first.release() == 2
    assert not any(key[0] in ("grounding-dino", "sam2") for key in _common.loaded_keys())


def test_phrase_spans_split_at_separators():
    class Tokenizer:
        cls_token_id, sep_token_id, pad_token_id = 101, 102, 0

        def convert_tokens_to_ids(self, token):
            return 1012

    # [CLS] red box . blue mug . [SEP] [PAD]
    assert _phrase_spans([101, 7, 10, 1012, 8, 11, 1012, 102, 0], Tokenizer()) == [[1, 2], [4, 5]]


# ---------------------------------------------------------------------------- weights and keys


def test_missing_weights_dir_names_the_field_the_path_and_the_model_id(tmp_path, tiny_sam2_dir, no_weights_anywhere):
    missing = tmp_path / "nowhere"
    config = GroundedSam2Config(grounding_dino_dir=str(missing), sam2_dir=str(tiny_sam2_dir), device="cpu")
    with pytest.raises(BackendUnavailable) as raised:
        config.build()
    message = str(raised.value)
    assert "GroundedSam2Config.grounding_dino_dir" in message and str(missing) in message
    assert "IDEA-Research/grounding-dino-tiny" in message and "huggingface-cli download" in message


def test_unset_weights_without_a_cache_say_where_to_put_them(tiny_grounding_dino_dir, no_weights_anywhere):
    config = GroundedSam2Config(grounding_dino_dir=str(tiny_grounding_dino_dir), device="cpu")
    with pytest.raises(
        BackendUnavailable, match=r"sam2_dir.*SCENECOMPLETE_WEIGHTS_DIR/sam2.1-hiera-large.*facebook/sam2.1-hiera-large"
    ):
        config.build()


def test_weights_are_found_under_the_weights_root(tiny_grounding_dino_dir, tiny_sam2_dir, monkeypatch, tmp_path):
    root = tmp_path / "weights"
    root.mkdir()
    (root / "grounding-dino-tiny").symlink_to(tiny_grounding_dino_dir)
    (root / "sam2.1-hiera-large").symlink_to(tiny_sam2_dir)
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(root))
    segmenter = GroundedSam2Config(device="cpu").build()
    assert segmenter.sam2_dir == root / "sam2.1-hiera-large"


def test_key_version_holds_both_weights_digests_and_keys_ignore_paths(config, tmp_path):
    version = config.key_version()
    assert version.startswith("1+grounding_dino_dir.") and "+sam2_dir." in version
    params = config.key_params()
    assert "grounding_dino_dir" not in params and "sam2_dir" not in params and "device" not in params
    assert params["box_threshold"] == 0.0


def test_uses_gpu_follows_the_device(config):
    assert not config.model_copy(update={"device": "cpu"}).uses_gpu()
