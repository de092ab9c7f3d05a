"""The benchmark's physics rows: committed simulator files read back and checked, and the summary."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest

from scenecomplete.benchmark.physics import (
    export_checks,
    physics_summary,
    reconstruction_row,
    refined_reconstruction,
    report_lines,
)
from scenecomplete.benchmark.run import manifest_reconstructions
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


def test_the_refined_row_moves_each_mesh_by_its_refinement_alone():
    store, manifest = _committed()
    chosen = manifest_reconstructions(store, manifest, (48, 64))[0]["pipeline"]
    same = refined_reconstruction(store, manifest, chosen)
    assert same is not None and len(same.meshes) == len(chosen.meshes)
    # The boxes rest: the refinement leaves them (within a millimetre) where they were.
    assert all(np.abs(a.vertices - b.vertices).max() < 1e-3 for a, b in zip(same.meshes, chosen.meshes, strict=True))
    # A refinement 5 cm along the camera's x moves that mesh, and only it, by as much.
    document = json.loads(store.get_bytes(manifest.files["simulation/refined.json"]))
    scene = json.loads(store.get_bytes(manifest.files["simulation/scene.json"]))
    exported = np.linalg.inv(np.asarray(scene["world_from_camera"])) @ np.asarray(scene["objects"][0]["pose"])
    exported[0, 3] += 0.05
    document["objects"][0]["pose_camera"] = exported.tolist()
    files = dict(manifest.files)
    files["simulation/refined.json"] = store.put_bytes("edited/refined.json", json.dumps(document).encode(), "application/json")
    moved = refined_reconstruction(store, manifest.model_copy(update={"files": files}), chosen)
    assert moved is not None
    first = manifest.objects.index(next(o for o in manifest.objects if o.object_index == document["objects"][0]["index"]))
    shift = moved.meshes[first].vertices - chosen.meshes[first].vertices
    assert np.allclose(shift, [0.05, 0.0, 0.0], atol=1.5e-3)
    without = {k: v for k, v in manifest.files.items() if k != "simulation/refined.json"}
    assert refined_reconstruction(store, manifest.model_copy(update={"files": without}), chosen) is None


def test_the_refined_figures_are_reported_apart_from_the_exports():
    row = {"settled": False, "objects": 4, "objects_settled": 2, "cpu_s": 0.8, "max_penetration_m": 0.01,
           "refined_objects_settled": 3, "refined_max_penetration_m": 0.001, "refine_mean_shift_m": 0.004, "refine_cpu_s": 0.2}
    summary = physics_summary([{"physics": {"pipeline": {**row, "loads": True, "urdfs": 5, "urdfs_parsed": 5}, "ground_truth": row}}])
    recon = summary["pipeline"]
    assert recon["settled_objects_pct"] == 50.0 and recon["refined_settled_objects_pct"] == 75.0
    assert recon["refine_mean_shift_mm"] == 4.0 and recon["refine_cpu_s_per_object"] == 0.05
    lines = report_lines(summary)
    assert any(line.startswith("| reconstruction | 1 | 4 | 100.0 | 100.0 | 50.0 |") for line in lines)
    assert any(line.startswith("| reconstruction | 75.0 | 1.00 | 4.0 | 0.05 |") for line in lines)
