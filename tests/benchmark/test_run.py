"""The benchmark runner end to end on one small generated scene."""

from __future__ import annotations

import json

import pytest

from scenecomplete.benchmark.run import run_benchmark
from scenecomplete.benchmark.scenes import write_benchmark_set
from scenecomplete.evaluation import MetricsConfig


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    write_benchmark_set(str(root), seeds=[5], resolution=(320, 240), n_objects=3)
    return root


def test_baselines_are_scored_and_reported(tiny_set, tmp_path):
    metrics = MetricsConfig(n_volume_samples=200_000, n_object_volume_samples=50_000, n_surface_points=512,
                            n_object_surface_points=256)
    summary = run_benchmark(tmp_path, dataset_url=str(tiny_set), methods=["partial", "hull_extrude", "oracle"],
                            metrics=metrics, previews=1)
    table = summary["methods"]
    assert table["oracle"]["miou"] == pytest.approx(1.0)
    assert table["oracle"]["gc"] == 0.0
    assert 0.0 < table["partial"]["miou"] < table["hull_extrude"]["miou"] < 1.0
    assert summary["ratios_vs_partial"]["partial"]["miou"] == pytest.approx(1.0)
    report = (tmp_path / "report.md").read_text()
    assert "| PartialDecomp |" in report and "| Oracle | 1.000 |" in report
    assert (tmp_path / "iou_vs_visible.png").exists()
    assert len(list((tmp_path / "previews").glob("*.png"))) == 1
    scene = json.loads(next((tmp_path / "scenes").glob("*.json")).read_text())
    assert {o["category"] for o in scene["objects"]} <= {"box", "cylinder", "fruit", "tool", "concave", "other"}


def test_best_of_hypotheses_picks_each_objects_closest_hypothesis_by_ground_truth():
    import numpy as np
    import trimesh

    from scenecomplete.benchmark.baselines import Reconstruction, base_method
    from scenecomplete.benchmark.report import _label
    from scenecomplete.benchmark.run import best_of_hypotheses

    truth = trimesh.creation.box(extents=(0.06, 0.04, 0.08))
    shrunk = trimesh.creation.box(extents=(0.03, 0.02, 0.04))
    shifted = truth.copy().apply_translation([0.03, 0.0, 0.0])
    stray = trimesh.creation.icosphere(radius=0.02).apply_translation([0.3, 0.0, 0.0])
    masks = np.zeros((2, 20, 20), bool)
    masks[0, 2:10, 2:10] = True
    masks[1, 12:18, 12:18] = True  # matches no ground-truth object
    selected = Reconstruction([shrunk, stray], masks, [None, None], None)
    best = best_of_hypotheses([truth], masks[:1], selected, [[shrunk, truth, shifted], [stray, shrunk]], samples=20_000)
    assert best.meshes[0] is truth
    assert best.meshes[1] is stray
    assert base_method("pipeline_best_of_k") == "pipeline" and base_method("pipeline_seed0") == "pipeline"
    assert "best of K" in _label("pipeline_best_of_k") and _label("pipeline_seed0").endswith("(seed 0 only)")


def test_a_failing_scene_is_recorded_and_the_benchmark_goes_on(tiny_set, tmp_path):
    import shutil

    # Two copies of the tiny scene; the one that sorts first has a 0-byte depth image.
    dataset = tmp_path / "set"
    shutil.copytree(tiny_set, dataset)
    shutil.copytree(dataset / "test" / "000000", dataset / "test" / "000001")
    (dataset / "test" / "000000" / "depth" / "000000.png").write_bytes(b"")
    metrics = MetricsConfig(n_volume_samples=20_000, n_object_volume_samples=5_000, n_surface_points=128,
                            n_object_surface_points=64)
    out = tmp_path / "out"
    summary = run_benchmark(out, dataset_url=str(dataset), methods=["partial"], metrics=metrics, previews=0)
    assert summary["scenes"] == 1 and list(summary["failed"]) == ["test-000000-000000"]
    assert "depth" in summary["failed"]["test-000000-000000"]
    failed = json.loads((out / "scenes" / "test-000000-000000.json").read_text())
    assert failed["failed"] and failed["failure"]["stage"] == "read"
    assert "partial" in json.loads((out / "scenes" / "test-000001-000000.json").read_text())["methods"]


def test_the_pipelines_ingest_limits_bind_the_frames_the_benchmark_reads(tiny_set, tmp_path):
    # Baselines alone still read frames under `--set ingest.limits.*`, as `scenecomplete run` does.
    summary = run_benchmark(tmp_path, dataset_url=str(tiny_set), methods=["partial"], previews=0,
                            overrides={"ingest.limits.max_pixels": 320 * 240 - 1})
    assert summary["scenes"] == 0 and list(summary["failed"]) == ["test-000000-000000"]
    assert "ingest.limits.max_pixels" in summary["failed"]["test-000000-000000"]


def test_samples_get_their_rows_and_their_table(tiny_set, tmp_path):
    metrics = MetricsConfig(n_volume_samples=100_000, n_object_volume_samples=20_000, n_surface_points=256,
                            n_object_surface_points=128, compute_gc=False, compute_mmd=False)
    summary = run_benchmark(tmp_path, dataset_url=str(tiny_set), methods=["pipeline"], seeds=3, metrics=metrics,
                            previews=0, overrides={"select.samples": 3})
    rows = summary["samples"]
    assert rows["scenes"] == 1 and 2 <= rows["samples_mean"] <= 3
    assert rows["best_of_n_miou"] >= rows["top1_miou"]
    assert rows["best_of_n_cd"] <= rows["top1_cd"]
    assert 0.0 < rows["diversity"] < 1.0
    assert rows["free_space_samples"] >= 0.0 and rows["depth_disagreement_samples"] > 0.0
    assert rows["calibration_objects"] >= 1 and rows["seconds_per_sample"] > 0
    scene = json.loads(next((tmp_path / "scenes").glob("*.json")).read_text())
    assert scene["samples"]["sample_miou"][0] == pytest.approx(scene["methods"]["pipeline"]["miou"], abs=0.03)
    assert sum(scene["samples"]["weights"]) == pytest.approx(1.0)
    report = (tmp_path / "report.md").read_text()
    assert "scene MIoU (best of N)" in report and "calibration: Spearman" in report
