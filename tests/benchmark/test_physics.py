"""The benchmark's physics rows: committed simulator files read back and checked, and the summary."""

from __future__ import annotations

import uuid

import pytest

from scenecomplete.benchmark.physics import export_checks, physics_summary, reconstruction_row, report_lines
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, box_frame

pytest.importorskip("mujoco")
pytest.importorskip("yourdfpy")


def _committed():
    store = ArtifactStore(f"memory://physics-{uuid.uuid4().hex}")
    config = PipelineConfig(profile="custom", seeds=1, stages={stage: make() for stage, make in SIMPLE.items()})
    return store, reconstruct_frame(box_frame(), config, store)


def test_committed_files_load_and_every_urdf_parses():
    store, manifest = _committed()
    checks = export_checks(store, manifest)
    assert checks == {"exported": True, "loads": True, "urdfs": 3, "urdfs_parsed": 3, "error": ""}
    row = reconstruction_row(store, manifest)
    assert row["objects"] == 2 and "per_object" not in row


def test_a_broken_scene_file_is_counted_as_not_loading():
    store, manifest = _committed()
    files = dict(manifest.files)
    files["simulation/scene.xml"] = store.put_bytes("broken/scene.xml", b"<mujoco><worldbody><body>", "application/xml")
    checks = export_checks(store, manifest.model_copy(update={"files": files}))
    assert not checks["loads"] and checks["error"].startswith("MuJoCo:")
    missing = {k: v for k, v in manifest.files.items() if not k.startswith("simulation/")}
    assert export_checks(store, manifest.model_copy(update={"files": missing}))["exported"] is False


def test_the_summary_counts_objects_and_scenes():
    settled = {"settled": True, "objects": 3, "objects_settled": 3, "cpu_s": 0.6, "max_penetration_m": 0.001}
    unsettled = {"settled": False, "objects": 2, "objects_settled": 1, "cpu_s": 0.4, "max_penetration_m": 0.003}
    records = [
        {"physics": {"pipeline": {**settled, "loads": True, "urdfs": 4, "urdfs_parsed": 4}, "ground_truth": settled}},
        {"physics": {"pipeline": {**unsettled, "loads": False, "urdfs": 3, "urdfs_parsed": 2}, "ground_truth": settled}},
        {"physics": {"pipeline": {}}},  # an empty scene: nothing to export
    ]
    summary = physics_summary(records)
    recon, truth = summary["pipeline"], summary["ground_truth"]
    assert recon["scenes"] == 2 and recon["objects"] == 5
    assert recon["settled_objects_pct"] == pytest.approx(80.0) and recon["settled_scenes_pct"] == pytest.approx(50.0)
    assert recon["loads_pct"] == pytest.approx(50.0) and recon["urdf_parse_pct"] == pytest.approx(600 / 7)
    assert recon["cpu_s_per_object"] == pytest.approx(0.2) and recon["max_penetration_mm"] == pytest.approx(2.0)
    assert truth["settled_objects_pct"] == 100.0
    lines = report_lines(summary)
    assert any(line.startswith("| reconstruction | 2 | 5 | 50.0 | 85.7 | 80.0 | 50.0 |") for line in lines)
    assert any(line.startswith("| ground truth (ceiling) | 2 | 6 | – | – | 100.0 |") for line in lines)
    assert physics_summary([{"scene_id": "x"}]) == {} and report_lines({}) == []
