"""The classical segmenter: geometric masks, the paper's selection, prompts matched to objects."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.enumerate import ClassicalEnumerateConfig
from scenecomplete.backends.classical.segment import (
    ClassicalSegmentConfig,
    ClassicalSegmenter,
    assign_prompts,
    prompt_similarity,
)
from scenecomplete.backends.classical.tabletop import TabletopObject
from scenecomplete.geometry.plane import plane_angle_deg
from scenecomplete.model import ObjectPrompt
from scenecomplete.stages.contracts import Segmentation, Segmenter
from scenecomplete.stages.shared import mask_iou
from tests.backends.classical.tabletop_scenes import cluttered_scene, empty_table_scene, no_plane_scene


@pytest.fixture(scope="module")
def scene():
    return cluttered_scene(np.random.default_rng(0))


@pytest.fixture(scope="module")
def segmenter():
    return ClassicalSegmentConfig().build()


def truth_colour_of(segment_mask, scene) -> str:
    index = int(np.argmax([mask_iou(segment_mask, t) for t in scene.masks]))
    return scene.objects[index].colour_name


def test_config_builds_a_segmenter():
    config = ClassicalSegmentConfig(duplicate_iou=0.4)
    assert (config.stage, config.name) == ("segment", "classical")
    assert isinstance(config.build(), ClassicalSegmenter)
    assert isinstance(config.build(), Segmenter)
    assert config.key_params()["duplicate_iou"] == 0.4
    for name, field in ClassicalSegmentConfig.model_fields.items():
        assert field.description, name


def test_segments_with_the_enumerators_prompts(scene, segmenter):
    prompts = ClassicalEnumerateConfig().build().enumerate(scene.frame)
    result = segmenter.segment(scene.frame, prompts)
    assert isinstance(result, Segmentation)
    assert len(result.segments) == 4
    assert plane_angle_deg(result.table_plane, scene.table_plane) < 2.0
    assert abs(result.table_plane[3] - scene.table_plane[3]) < 0.005
    masks = np.stack([s.mask for s in result.segments])
    assert masks.sum(axis=0).max() == 1  # disjoint
    for segment in result.segments:
        assert segment.prompt in prompts  # each object keeps its own prompt ...
        assert segment.prompt.text.split()[0] == truth_colour_of(segment.mask, scene)  # ... of its colour
        assert max(mask_iou(segment.mask, t) for t in scene.masks) >= 0.8
        assert 0.0 <= segment.score <= 1.0
    assert len({id(s.prompt) for s in result.segments}) == 4


def test_free_form_prompts_are_matched_and_missing_ones_generated(scene, segmenter):
    prompts = [
        ObjectPrompt(text="green tennis ball", score=0.9),
        ObjectPrompt(text="red cracker box", score=0.8),
        ObjectPrompt(text="blue soup can", score=0.7),
        ObjectPrompt(text="purple banana", score=0.6),  # nothing of the kind on the table
    ]
    result = segmenter.segment(scene.frame, prompts)
    assert len(result.segments) == 4  # the yellow box is not dropped for lack of a prompt
    by_colour = {truth_colour_of(s.mask, scene): s.prompt.text for s in result.segments}
    assert by_colour == {
        "green": "green tennis ball",
        "red": "red cracker box",
        "blue": "blue soup can",
        "yellow": "yellow box",
    }
    assert "purple banana" in result.message
    assert "yellow box" in result.message


def test_no_prompts_still_segments_everything(scene, segmenter):
    result = segmenter.segment(scene.frame, [])
    assert sorted(s.prompt.text for s in result.segments) == [
        "blue cylinder",
        "green round object",
        "red box",
        "yellow box",
    ]


def test_empty_table_gives_no_segments_and_says_so(segmenter):
    frame = empty_table_scene(np.random.default_rng(0)).frame
    result = segmenter.segment(frame, [ObjectPrompt(text="red box")])
    assert result.segments == []
    assert result.table_plane is not None
    assert "nothing stands on the table" in result.message
    assert "red box" in result.message


def test_no_table_plane_is_reported(segmenter):
    result = segmenter.segment(no_plane_scene(np.random.default_rng(0)).frame, [])
    assert result.table_plane is None
    assert "no table plane" in result.message


# ------------------------------------------------------------------------- prompt matching


_LIT_RGB = {"red": (190, 35, 35), "yellow": (225, 200, 50), "orange": (235, 125, 30), "grey": (120, 120, 125)}


def _object(colour: str, shape: str) -> TabletopObject:
    return TabletopObject(
        mask=np.zeros((2, 2), bool),
        score=0.9,
        colour=colour,
        shape=shape,
        extent=np.zeros(3),
        rgb=np.array(_LIT_RGB.get(colour, (128, 128, 128)), float),
    )


@pytest.mark.parametrize(
    "text, colour, shape, better_than",
    [
        ("red box", "red", "box", "red cylinder"),
        ("yellow mustard bottle", "yellow", "cylinder", "blue mustard bottle"),
        ("orange", "orange", "round object", "green apple"),
        ("grey metal can", "grey", "cylinder", "white can"),
        ("dark red marker", "red", "elongated object", "red box"),
        ("green orange", "green", "round object", "orange box"),  # the fruit, in green
    ],
)
def test_prompt_similarity_prefers_the_matching_description(text, colour, shape, better_than):
    obj = _object(colour, shape)
    assert prompt_similarity(text, obj) > prompt_similarity(better_than, obj)
    assert prompt_similarity(text, obj) > 0


def test_measured_colour_tells_cyan_from_blue_and_magenta_from_pink():
    cyan_can = TabletopObject(np.zeros((2, 2), bool), 0.9, "blue", "cylinder", np.zeros(3), np.array([40.0, 185, 195]))
    blue_box = TabletopObject(np.zeros((2, 2), bool), 0.9, "blue", "box", np.zeros(3), np.array([35.0, 75, 195]))
    magenta = TabletopObject(np.zeros((2, 2), bool), 0.9, "pink", "box", np.zeros(3), np.array([205.0, 50, 150]))
    assert prompt_similarity("cyan peach", cyan_can) > prompt_similarity("cyan peach", blue_box)
    assert prompt_similarity("magenta sponge", magenta) == pytest.approx(prompt_similarity("pink sponge", magenta))
    prompts = [ObjectPrompt(text="blue power drill"), ObjectPrompt(text="cyan peach")]
    assert assign_prompts([cyan_can, blue_box], prompts) == [1, 0]


def test_assignment_is_one_to_one_and_skips_misfits():
    objects = [_object("red", "box"), _object("red", "box"), _object("blue", "cylinder")]
    prompts = [ObjectPrompt(text="red box"), ObjectPrompt(text="green ball"), ObjectPrompt(text="blue can")]
    assigned = assign_prompts(objects, prompts)
    assert sorted(i for i in assigned if i is not None) == [0, 2]
    assert assigned[2] == 2
    assert assigned.count(None) == 1


# ------------------------------------------------------------------------- benchmark scenes


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 24, 26])
def test_benchmark_scene_masks(seed, segmenter):
    """YCB clutter from the benchmark generator (touching, leaning, occluding objects)."""
    scenes = pytest.importorskip("scenecomplete.benchmark.scenes")
    sample = scenes.generate_scene(seed).to_sample()
    result = segmenter.segment(sample.frame, [])
    truths = [obj.visible_mask for obj in sample.ground_truth.objects]
    best = [max((mask_iou(s.mask, t) for s in result.segments), default=0.0) for t in truths]
    assert plane_angle_deg(result.table_plane, sample.ground_truth.table_plane) < 2.0
    assert np.mean(best) >= 0.8, best
    assert len(result.segments) <= len(truths) + 1
