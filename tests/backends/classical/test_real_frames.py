"""The tabletop analysis on real sensor frames (the shared development set; skipped without it).

Only what a real frame shows and a generated one cannot: printed objects in one piece, caps
and handles on their bodies, a small table standing on the floor, a 1280x720 GraspNet frame.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from scenecomplete.backends.classical.tabletop import TabletopParams, analyze_tabletop
from scenecomplete.datasets.upstream import UpstreamReader
from tests.support.realdata import require_realdata


@pytest.fixture(scope="module")
def frames():
    root = require_realdata()
    return root, UpstreamReader(str(root))


def instance_iou(root, scene_id: str, mask: np.ndarray) -> float:
    truth = cv2.imread(str(root / scene_id / "gt" / "instance.png"), cv2.IMREAD_UNCHANGED) > 0
    return float((truth & mask).sum() / max(1, (truth | mask).sum()))


@pytest.mark.parametrize("scene_id", ["6dofgn_cheezit", "6dofgn_mustard", "6dofgn_red_mug", "6dofgn_sugar"])
def test_a_printed_box_a_bottle_with_its_cap_and_a_mug_with_its_handle_are_one_piece(frames, scene_id):
    root, reader = frames
    analysis = analyze_tabletop(reader.read(scene_id).frame)
    assert len(analysis.objects) == 1, analysis.message
    assert instance_iou(root, scene_id, analysis.objects[0].mask) >= 0.8


def test_without_the_part_rule_the_cap_comes_off(frames):
    _, reader = frames
    frame = reader.read("6dofgn_mustard").frame
    assert len(analyze_tabletop(frame, TabletopParams(part_fraction=1e-4)).objects) == 2


def test_a_small_table_on_a_carpet_is_the_support_not_the_floor(frames):
    root, reader = frames
    analysis = analyze_tabletop(reader.read("ucn_demo_000005").frame)
    assert "above a larger plane" in analysis.message
    counted = json.loads((root / "ucn_demo_000005" / "gt" / "info.json").read_text())["n_objects_by_eye"]
    assert abs(len(analysis.objects) - counted) <= 1


def test_the_1280x720_graspnet_example_finds_its_table(frames):
    root, reader = frames
    frame = reader.read("scenecomplete_example").frame
    assert frame.shape == (720, 1280)
    analysis = analyze_tabletop(frame)
    assert analysis.table_plane is not None, analysis.message
    assert "1/2 resolution" in analysis.message
    counted = json.loads((root / "scenecomplete_example" / "gt" / "info.json").read_text())["n_objects_by_eye"]
    assert len(analysis.objects) <= 2 * counted
