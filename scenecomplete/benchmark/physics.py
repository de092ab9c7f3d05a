"""The benchmark's physics rows: do the committed simulator files load, and does the scene settle.

For every scene the pipeline committed, the files under ``simulation/`` are read back from the
store into a folder, as a user would download them, and MuJoCo loads ``scene.xml`` from there;
every URDF is parsed with ``yourdfpy`` (meshes included) and validated. The settle check is the
manifest's (the simulate stage ran it). The ground truth is exported and settled under the same
parameters on the same table: its settled % is the ceiling of the reconstruction's.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from scenecomplete.benchmark.baselines import Reconstruction
from scenecomplete.datasets.meshes import object_mesh
from scenecomplete.errors import BackendUnavailable
from scenecomplete.model import SceneManifest, SceneSample
from scenecomplete.simulation import SimObject, export_scene
from scenecomplete.simulation.params import ExportParams
from scenecomplete.storage import ArtifactStore

PREFIX = "simulation/"


def export_checks(store: ArtifactStore, manifest: SceneManifest) -> dict[str, Any]:
    """``loads`` (MuJoCo), ``urdfs`` and ``urdfs_parsed`` of a committed scene's simulator files."""
    files = {role[len(PREFIX) :]: ref for role, ref in manifest.files.items() if role.startswith(PREFIX)}
    checks: dict[str, Any] = {"exported": "scene.xml" in files, "loads": False, "urdfs": 0, "urdfs_parsed": 0, "error": ""}
    if not checks["exported"]:
        checks["error"] = "no simulation/scene.xml in the manifest"
        return checks
    from scenecomplete.simulation.settle import mujoco_module

    mujoco = mujoco_module()
    with tempfile.TemporaryDirectory(prefix="scenecomplete-physics-") as folder:
        root = Path(folder)
        for name, ref in files.items():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes(store.get_bytes(ref))
        try:
            mujoco.MjModel.from_xml_path(str(root / "scene.xml"))
            checks["loads"] = True
        except ValueError as error:
            checks["error"] = f"MuJoCo: {error}"
        urdfs = sorted((root / "urdf").glob("*.urdf"))
        checks["urdfs"] = len(urdfs)
        checks["urdfs_parsed"] = sum(_parses(path) for path in urdfs)
    return checks


def _parses(path: Path) -> bool:
    try:
        import yourdfpy
    except ImportError as error:
        raise BackendUnavailable("the physics rows parse URDFs with yourdfpy: pip install 'scenecomplete[simulation]'") from error
    try:
        robot = yourdfpy.URDF.load(str(path), build_collision_scene_graph=True, load_collision_meshes=True)
    except Exception:  # noqa: BLE001 - any failure to parse is the finding this row counts
        return False
    return bool(robot.validate())


def ground_truth_settle(sample: SceneSample, table_plane: np.ndarray | None, params: ExportParams) -> dict[str, Any]:
    """The ground-truth scene exported and settled as the pipeline's is: the ceiling."""
    assert sample.ground_truth is not None  # the callers score only frames with ground truth
    objects = [
        SimObject(index, obj.name, object_mesh(obj), obj.pose.as_matrix())
        for index, obj in enumerate(sample.ground_truth.objects)
    ]
    return export_scene(objects, table_plane, params).report.summary()


def reconstruction_row(store: ArtifactStore, manifest: SceneManifest) -> dict[str, Any]:
    """The reconstruction's settle check (from the manifest) and its file checks; empty for a
    scene with no objects, which has nothing to export."""
    if not manifest.objects:
        return {}
    settle = dict(manifest.metrics.get("settle") or {})
    settle.pop("per_object", None)
    return {**settle, **export_checks(store, manifest)}


def physics_record(
    store: ArtifactStore, manifest: SceneManifest, sample: SceneSample, table_plane: np.ndarray | None, params: ExportParams
) -> dict[str, Any]:
    """A generated scene's physics row: the reconstruction's and the ground truth's."""
    return {"pipeline": reconstruction_row(store, manifest), "ground_truth": ground_truth_settle(sample, table_plane, params)}


def refined_reconstruction(store: ArtifactStore, manifest: SceneManifest, chosen: Reconstruction) -> Reconstruction | None:
    """The reconstruction with every exported object moved to its physically refined pose
    (``simulation/refined.json``; docs/simulation.md), the meshes unchanged: scored beside the
    unrefined one, it says whether refinement brings the scene closer to the ground truth. None
    when the scene has no refinement."""
    if "simulation/refined.json" not in manifest.files or "simulation/scene.json" not in manifest.files:
        return None
    scene = json.loads(store.get_bytes(manifest.files["simulation/scene.json"]))
    refined = {row["index"]: np.asarray(row["pose_camera"]) for row in json.loads(store.get_bytes(manifest.files["simulation/refined.json"]))["objects"]}
    camera_from_world = np.linalg.inv(np.asarray(scene["world_from_camera"]))
    exported = {row["index"]: camera_from_world @ np.asarray(row["pose"]) for row in scene["objects"]}
    meshes = []
    for obj, mesh in zip(manifest.objects, chosen.meshes, strict=True):
        moved = mesh.copy()
        if obj.object_index in refined:
            # The mesh is placed at the exported pose: the refinement is the change from it.
            moved.apply_transform(refined[obj.object_index] @ np.linalg.inv(exported[obj.object_index]))
        meshes.append(moved)
    return Reconstruction(meshes, chosen.masks, list(chosen.source_index), chosen.table_plane)


def physics_summary(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Over the scenes that have a physics row: load %, URDF parse %, settled % of objects and of
    scenes, and export + settle CPU seconds per object, for the reconstruction and the ground truth."""
    rows = [record["physics"] for record in records if record.get("physics")]
    if not rows:
        return {}
    summary = {}
    for side in ("pipeline", "ground_truth"):
        found = [row[side] for row in rows if row.get(side)]
        if not found:
            continue
        objects = sum(r.get("objects", 0) for r in found)
        summary[side] = {
            "scenes": len(found),
            "objects": objects,
            "settled_objects_pct": _pct(sum(r.get("objects_settled", 0) for r in found), objects),
            "settled_scenes_pct": _pct(sum(bool(r.get("settled")) for r in found), len(found)),
            "cpu_s_per_object": sum(r.get("cpu_s", 0.0) for r in found) / objects if objects else float("nan"),
            "max_penetration_mm": 1e3 * float(np.mean([r.get("max_penetration_m", 0.0) for r in found])) if found else float("nan"),
            **_refined_summary(found, objects),
        }
    pipeline = [row["pipeline"] for row in rows if row.get("pipeline")]
    if not pipeline:
        return summary
    summary["pipeline"]["loads_pct"] = _pct(sum(bool(r.get("loads")) for r in pipeline), len(pipeline))
    summary["pipeline"]["urdf_parse_pct"] = _pct(sum(r.get("urdfs_parsed", 0) for r in pipeline), sum(r.get("urdfs", 0) for r in pipeline))
    return summary


def _refined_summary(found: Sequence[dict[str, Any]], objects: int) -> dict[str, float]:
    """The refined poses' own settle check and how far refinement moved objects: a different
    figure from the export's settled %, which is of the poses as reconstructed."""
    refined = [r for r in found if "refined_objects_settled" in r]
    if not refined:
        return {}
    count = sum(r.get("objects", 0) for r in refined)
    return {
        "refined_settled_objects_pct": _pct(sum(r["refined_objects_settled"] for r in refined), count),
        "refined_max_penetration_mm": 1e3 * float(np.mean([r["refined_max_penetration_m"] for r in refined])),
        "refine_mean_shift_mm": 1e3 * sum(r["refine_mean_shift_m"] * r.get("objects", 0) for r in refined) / count if count else float("nan"),
        "refine_cpu_s_per_object": sum(r["refine_cpu_s"] for r in refined) / count if count else float("nan"),
    }


def _pct(part: float, whole: float) -> float:
    return 100.0 * part / whole if whole else float("nan")


def report_lines(summary: dict[str, Any]) -> list[str]:
    """The physics table of a benchmark report (empty without a physics summary)."""
    if not summary:
        return []
    recon, truth = summary.get("pipeline", {}), summary.get("ground_truth", {})
    lines = ["", "Simulation export (docs/simulation.md): MuJoCo load, URDF parse (yourdfpy), settle check (2 s: < 1 cm, < 10°):", "",
             "| scene set | scenes | objects | loads % | URDF parse % | settled % (objects) | settled % (scenes) | mean max penetration mm | CPU s / object |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, row in (("reconstruction", recon), ("ground truth (ceiling)", truth)):
        if row:
            lines.append(
                f"| {label} | {row['scenes']} | {row['objects']} | {_cell(row.get('loads_pct'))} | {_cell(row.get('urdf_parse_pct'))} | "
                f"{_cell(row['settled_objects_pct'])} | {_cell(row['settled_scenes_pct'])} | {_cell(row['max_penetration_mm'], 2)} | "
                f"{_cell(row['cpu_s_per_object'], 2)} |"
            )
    refined = [(label, row) for label, row in (("reconstruction", recon), ("ground truth", truth)) if "refined_settled_objects_pct" in row]
    if refined:
        lines += ["", "Physical refinement (simulate.refine; refined.json): the settled % of the refined poses is their own check, "
                  "not the export's figure above:", "",
                  "| scene set | settled % (objects), refined poses | mean max penetration mm, refined | mean shift mm | refine CPU s / object |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for label, row in refined:
            lines.append(
                f"| {label} | {_cell(row['refined_settled_objects_pct'])} | {_cell(row['refined_max_penetration_mm'], 2)} | "
                f"{_cell(row['refine_mean_shift_mm'], 1)} | {_cell(row['refine_cpu_s_per_object'], 2)} |"
            )
    return lines


def _cell(value: float | None, digits: int = 1) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"
