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
