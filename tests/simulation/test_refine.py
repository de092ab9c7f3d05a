"""The physical refinement: overlaps pushed apart, floating objects brought down, resting ones left
alone; its poses are an alternative output, and its own settle check never replaces the export's."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from scenecomplete.simulation import MujocoExportConfig, SimObject, export_scene
from scenecomplete.simulation.decompose import decimated, surface_deviation
from tests.simulation.test_export import BOX, CONFIG, PLANE, on_table, stable_scene

pytest.importorskip("mujoco")


def test_a_resting_scene_is_left_where_it_is():
    report = export_scene(stable_scene(), PLANE, CONFIG).report
    assert report.settled and report.refined is not None and report.refined.settled
    assert all(o.shift_m < 1e-3 and o.turn_deg < 0.5 for o in report.refined.objects)


def test_interpenetrating_objects_are_pushed_apart_and_then_rest():
    first = SimObject(0, "box", BOX, on_table(BOX, 0.05))
    second = SimObject(1, "box", BOX, on_table(BOX, 0.05, x=0.04))  # 2 cm into the first
    export = export_scene([first, second], PLANE, CONFIG)
    report = export.report
    assert not report.settled and report.max_penetration_m > 0.015  # the export as it is: still a failure
    refined = report.refined
    assert refined is not None and refined.settled and refined.max_penetration_m < 2e-3
    a, b = refined.objects
    # Apart along the contact normal (camera x here), by about the overlap, and not thrown.
    gap = np.asarray(b.pose_camera)[0, 3] - np.asarray(a.pose_camera)[0, 3]
    assert gap == pytest.approx(0.06, abs=0.004)
    assert max(a.shift_m, b.shift_m) < 0.03 and max(a.turn_deg, b.turn_deg) < 5.0
    stored = json.loads(export.files["refined.json"])
    assert [row["index"] for row in stored["objects"]] == [0, 1]
    assert b"obj_001" in export.files["refined.xml"]


def test_a_floating_object_comes_down_onto_the_table():
    floating = SimObject(0, "box", BOX, on_table(BOX, 0.08))  # 3 cm above the table
    report = export_scene([floating], PLANE, CONFIG).report
    assert not report.settled
    assert report.refined is not None and report.refined.settled
    (row,) = report.refined.objects
    assert row.shift_m == pytest.approx(0.03, abs=0.003)
    assert np.asarray(row.pose_camera)[2, 3] == pytest.approx(0.6 - 0.05, abs=0.002)  # its bottom on the table


def test_the_summary_keeps_the_refined_figures_apart_and_refinement_can_be_off():
    summary = export_scene(stable_scene(), PLANE, CONFIG).report.summary()
    assert {"refined_objects_settled", "refined_max_penetration_m", "refine_mean_shift_m", "refine_cpu_s"} <= set(summary)
    off = export_scene(stable_scene(), PLANE, MujocoExportConfig(refine=False))
    assert off.report.refined is None and "refined.json" not in off.files
    assert "refined_objects_settled" not in off.report.summary()


def test_a_decimation_that_strays_from_the_mesh_is_redone_with_more_faces():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20,480 faces
    coarse = decimated(sphere, 100)
    assert len(coarse.faces) <= 120
    tolerance = 0.5 * surface_deviation(sphere, coarse)
    finer = decimated(sphere, 100, tolerance)
    assert len(finer.faces) > 150 and surface_deviation(sphere, finer) <= tolerance
    assert decimated(sphere, 100, 1e-9) is sphere  # no reduction holds: the mesh itself


def test_surface_deviation_is_the_distance_between_surfaces():
    inner = trimesh.creation.icosphere(subdivisions=4, radius=0.050)
    outer = trimesh.creation.icosphere(subdivisions=4, radius=0.052)
    assert surface_deviation(inner, outer) == pytest.approx(0.002, abs=2e-4)
    assert surface_deviation(inner, inner) < 1e-6


def test_without_turns_a_tipping_object_only_translates():
    tipping = SimObject(0, "box", BOX, on_table(BOX, 0.06, tilt_deg=35.0))  # on an edge, 1 cm up
    turning = export_scene([tipping], PLANE, CONFIG).report.refined
    held = export_scene([tipping], PLANE, CONFIG.model_copy(update={"refine_turns": False})).report.refined
    assert turning is not None and held is not None
    assert turning.objects[0].turn_deg > 20.0  # it tips onto a face
    assert held.objects[0].turn_deg < 0.1 and held.objects[0].shift_m > 0.005  # it only comes down
