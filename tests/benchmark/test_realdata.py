"""The real-data benchmark: metric helpers on known geometry, a synthetic upstream-layout set end
to end, and (when the shared real frames are present) two real frames."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from scenecomplete.benchmark.realdata import (
    check_bars,
    count_ok,
    coverage_of,
    far_piece_indices,
    foreground_agreement,
    instance_agreement,
    largest_extent,
    piece_distances,
    read_frame_truth,
    run_real_benchmark,
    source_from_name,
    table_band_mask,
)
from scenecomplete.model import CameraIntrinsics
from tests.backends.classical.tabletop_scenes import BLUE_CYLINDER, RED_BOX, YELLOW_BOX, render
from tests.support.realdata import require_realdata

CAMERA = CameraIntrinsics(fx=100.0, fy=100.0, cx=49.5, cy=49.5, width=100, height=100)


# ---------------------------------------------------------------------------- metric helpers


def test_count_ok_allows_one_or_a_quarter():
    assert count_ok(1, 1) and count_ok(2, 1) and not count_ok(3, 1)
    assert count_ok(10, 8) and not count_ok(11, 8)  # max(1, 2) = 2
    assert count_ok(15, 12) and not count_ok(16, 12)  # 0.25 * 12 = 3
    assert count_ok(0, None) is None


def test_coverage_and_far_pieces_of_a_box_face():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))  # faces at +-0.05
    on_face = np.c_[np.linspace(-0.04, 0.04, 50), np.zeros(50), np.full(50, 0.05)]
    off = on_face + [0.0, 0.0, 0.02]  # 2 cm above the face: not covered, but not far
    stray = trimesh.creation.icosphere(radius=0.01).apply_translation([1.0, 0.0, 0.0])
    distances = piece_distances(np.vstack([on_face, off]), [box, stray])
    assert distances.shape == (2, 100)
    assert coverage_of(distances) == pytest.approx(0.5)
    assert np.allclose(distances[0, 50:], 0.02, atol=1e-6)
    assert np.isinf(distances[1]).all()  # beyond the horizon of the stray ball's box
    assert far_piece_indices(distances) == [1]
    assert far_piece_indices(piece_distances(np.zeros((0, 3)), [box])) == [0]
    assert np.isnan(coverage_of(np.zeros((1, 0))))
    assert coverage_of(np.zeros((0, 5))) == 0.0


def test_largest_extent_is_rotation_invariant():
    bar = trimesh.creation.box(extents=(0.5, 0.04, 0.04))
    bar.apply_transform(trimesh.transformations.rotation_matrix(np.radians(37), [0.3, 0.2, 1.0]))
    assert largest_extent(bar) == pytest.approx(0.5, abs=1e-3)


def test_instance_agreement_matches_one_to_one():
    instance = np.zeros((20, 20), int)
    instance[0:10, 0:10] = 1
    instance[10:20, 10:20] = 2
    predicted = np.zeros((3, 20, 20), bool)
    predicted[0, 0:10, 0:5] = True  # half of instance 1: IoU 0.5
    predicted[1, 10:20, 10:20] = True  # exactly instance 2
    predicted[2, 0:5, 15:20] = True  # background: matches nothing
    result = instance_agreement(instance, predicted)
    assert result["per_instance"] == pytest.approx([0.5, 1.0])
    assert result["mean_iou"] == pytest.approx(0.75)
    assert result["unmatched_predicted"] == 1
    none = instance_agreement(instance, np.zeros((0, 20, 20), bool))
    assert none["mean_iou"] == 0.0 and none["unmatched_predicted"] == 0


def test_foreground_agreement_is_the_iou_of_the_union():
    foreground = np.zeros((10, 10), bool)
    foreground[:, :5] = True
    predicted = np.zeros((2, 10, 10), bool)
    predicted[0, :, :3] = True
    predicted[1, :, 3:7] = True  # union 70 px, foreground 50, intersection 50
    assert foreground_agreement(foreground, predicted)["iou"] == pytest.approx(50 / 70)


def test_table_band_keeps_points_above_the_table_and_over_it():
    # A camera 1 m above a table that fills the left 60 columns; the floor (right) 0.8 m lower.
    depth = np.full((100, 100), 1.0)
    depth[:, 60:] = 1.8
    depth[40:50, 20:30] = 0.9  # a 10 cm tall object on the table
    depth[40:50, 75:85] = 0.95  # 5 cm above the table's plane but beyond its edge
    depth[5:8, 5:8] = 0.3  # 70 cm above the table: above the band
    plane = np.array([0.0, 0.0, -1.0, 1.0])  # z = 1, normal towards the camera
    band = table_band_mask(depth, CAMERA, plane)
    assert band[40:50, 20:30].all()
    assert band.sum() == 100  # the object only: not the box beyond the edge, not the high point
    # The footprint is shrunk by its margin: a curtain hanging at the table's edge is not an
    # object point, and with a positive margin it would be.
    depth[60:65, 60:62] = 0.95
    assert not table_band_mask(depth, CAMERA, plane)[60:65, 60:62].any()
    assert table_band_mask(depth, CAMERA, plane, margin=0.02)[60:65, 60:62].all()
    # A curtain over the table, from 0.7 m above it down to 5 cm: none of it is an object.
    depth[20:40, 40:50] = np.linspace(0.3, 0.95, 20)[:, None]
    assert not table_band_mask(depth, CAMERA, plane)[20:40, 40:50].any()
    assert table_band_mask(depth, CAMERA, plane)[40:50, 20:30].all()


def test_bars_pass_and_fail():
    overall = dict(count_ok_fraction=0.9, oversize_pieces=0, far_pieces=1, table_found_fraction=1.0, coverage=0.95,
                   free_space_violation=0.02, cpu_seconds_per_object=float("nan"))
    bars = check_bars(overall)
    assert bars["count_ok_fraction"]["pass"] and bars["coverage"]["pass"] and bars["oversize_pieces"]["pass"]
    assert not bars["far_pieces"]["pass"] and not bars["free_space_violation"]["pass"]
    assert not bars["cpu_seconds_per_object"]["pass"]  # undefined fails


def test_source_prefers_info_json_and_falls_back_to_the_folder_name(tmp_path):
    (tmp_path / "gt").mkdir()
    assert read_frame_truth(str(tmp_path), "ucn_demo_000003", (4, 4)).source == "ucn_demo"
    assert source_from_name("gqcnn_primesense_clutter_2") == "gqcnn_primesense_clutter"
    (tmp_path / "gt" / "info.json").write_text(json.dumps({"source_repo": "a/b", "n_objects": None, "n_objects_by_eye": 4}))
    truth = read_frame_truth(str(tmp_path), "ucn_demo_000003", (4, 4))
    assert (truth.source, truth.counted, truth.count_field) == ("a/b", 4, "n_objects_by_eye")
    cv2.imwrite(str(tmp_path / "gt" / "instance.png"), np.zeros((3, 4), np.uint8))
    with pytest.raises(Exception, match="frame 4x4"):
        read_frame_truth(str(tmp_path), "x", (4, 4))


# ---------------------------------------------------------------------------- end to end, synthetic


def _write_frame(folder: Path, scene, n_objects: int) -> None:
    folder.mkdir(parents=True)
    frame = scene.frame
    cv2.imwrite(str(folder / "rgb.png"), np.asarray(frame.rgb)[:, :, ::-1])
    cv2.imwrite(str(folder / "depth.png"), np.round(np.asarray(frame.depth) * 1000).astype(np.uint16))
    K = frame.intrinsics
    np.savetxt(folder / "cam_K.txt", [[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]])
    (folder / "gt").mkdir()
    (folder / "gt" / "info.json").write_text(json.dumps({"source_repo": "synthetic/tabletop", "n_objects": n_objects}))
    instance = np.zeros(frame.shape, np.uint8)
    for k, mask in enumerate(scene.masks):
        instance[mask] = k + 1
    cv2.imwrite(str(folder / "gt" / "instance.png"), instance)


def test_synthetic_upstream_set_is_scored_end_to_end(tmp_path):
    rng = np.random.default_rng(7)
    root = tmp_path / "frames"
    _write_frame(root / "two_boxes", render([RED_BOX, YELLOW_BOX], rng), n_objects=2)
    _write_frame(root / "wrong_count", render([BLUE_CYLINDER], rng), n_objects=5)  # deliberately wrong
    out = tmp_path / "out"
    summary = run_real_benchmark(out, str(root), seeds=1)
    records = {p.stem: json.loads(p.read_text()) for p in (out / "scenes").glob("*.json")}
    assert set(records) == {"two_boxes", "wrong_count"}
    good, wrong = records["two_boxes"], records["wrong_count"]
    assert not good["failed"] and not wrong["failed"]
    assert good["table_found"] and good["reference"] == "gt_instance"
    assert good["pieces"] == 2 and good["counted"] == 2 and good["count_ok"]
    assert wrong["pieces"] == 1 and wrong["counted"] == 5 and wrong["count_ok"] is False
    for record in (good, wrong):
        assert 0.8 <= record["coverage"] <= 1.0
        assert 0.0 <= record["free_space_violation"] <= 0.05
        assert record["oversize_pieces"] == 0 and record["far_pieces"] == 0
        assert record["cpu_seconds"] > 0 and record["wall_seconds"] > 0
        assert record["mask_agreement"]["mean_iou"] > 0.8
        assert record["mask_agreement"]["unmatched_predicted"] == 0
    assert summary["overall"]["count_ok_fraction"] == pytest.approx(0.5)
    assert summary["per_source"]["synthetic/tabletop"]["frames"] == 2
    report = (out / "report.md").read_text()
    assert "| synthetic/tabletop |" in report and "count within tolerance" in report
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    contact = cv2.imread(str(out / "contact" / "two_boxes.png"))
    assert contact.shape[1] == 3 * 640 and contact.shape[0] > 480
    assert sheet.shape[1] == 2 * (720 + 4)


def test_a_failing_frame_is_recorded_and_the_rest_go_on(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "frames"
    _write_frame(root / "a_good", render([RED_BOX], rng), n_objects=1)
    (root / "b_broken").mkdir()
    (root / "b_broken" / "rgb.png").write_bytes(b"not a png")
    summary = run_real_benchmark(tmp_path / "out", str(root), seeds=1)
    broken = json.loads((tmp_path / "out" / "scenes" / "b_broken.json").read_text())
    assert broken["failed"] and broken["error"]
    assert summary["overall"]["failed"] == 1 and summary["overall"]["frames"] == 2
    assert (tmp_path / "out" / "contact" / "b_broken.png").exists()
    assert not json.loads((tmp_path / "out" / "scenes" / "a_good.json").read_text())["failed"]


def test_the_pipelines_ingest_limits_bind_the_frames_read(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "frames"
    _write_frame(root / "a_good", render([RED_BOX], rng), n_objects=1)
    pixels = int(np.prod(cv2.imread(str(root / "a_good" / "rgb.png")).shape[:2]))
    summary = run_real_benchmark(tmp_path / "out", str(root), seeds=1, overrides={"ingest.limits.max_pixels": pixels - 1})
    record = json.loads((tmp_path / "out" / "scenes" / "a_good.json").read_text())
    assert record["failed"] and "ingest.limits.max_pixels" in record["error"]
    assert summary["overall"]["failed"] == 1


# ---------------------------------------------------------------------------- real frames


def test_two_real_frames_give_well_formed_outputs(tmp_path):
    from typer.testing import CliRunner

    from scenecomplete.cli import app

    root = require_realdata()
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["benchmark", "--dataset", str(root), "--out", str(out), "--seeds", "1",
                                      "--limit", "2", "--workers", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kind"] == "realdata" and summary["frames"] == 2
    assert set(summary["bars"]) >= {"coverage", "count_ok_fraction", "cpu_seconds_per_object"}
    for path in sorted((out / "scenes").glob("*.json")):
        record = json.loads(path.read_text())
        assert not record["failed"], record.get("error")
        assert isinstance(record["table_found"], bool) and isinstance(record["segmentation_message"], str)
        assert record["pieces"] >= 0 and record["counted"] >= 1
        assert np.isnan(record["coverage"]) or 0.0 <= record["coverage"] <= 1.0
        assert record["reference"] in {"gt_instance", "gt_foreground", "table_band", "pipeline_masks"}
        assert record["cpu_seconds"] > 0
        assert (out / "contact" / f"{path.stem}.png").exists()
    assert (out / "contact_sheet.png").exists() and "## Per source" in (out / "report.md").read_text()
