"""The YCB model set: names, ids, categories, watertight repair, cache, stable poses."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.benchmark import ycb
from scenecomplete.errors import InputError


def test_names_ids_and_categories_cover_all_78_models():
    names = ycb.ycb_object_names()
    assert len(names) == 78
    assert list(names) == sorted(names)
    ids = [ycb.ycb_obj_id(name) for name in names]
    assert len(set(ids)) == 78, "every model needs its own BOP object id"
    assert all(ycb.ycb_category(name) in ycb.CATEGORIES for name in names)
    assert set(ycb._CATEGORY_BY_NAME) == set(names), "the hand-written table names every model"
    assert all(ycb.ycb_name_from_id(ycb.ycb_obj_id(name)) == name for name in names[:5])


@pytest.mark.parametrize(
    ("name", "obj_id", "category"),
    [
        ("002_master_chef_can", 2, "cylinder"),
        ("003_cracker_box", 3, "box"),
        ("011_banana", 11, "fruit"),
        ("025_mug", 25, "concave"),
        ("024_bowl", 24, "concave"),
        ("048_hammer", 48, "tool"),
        ("065-a_cups", 6501, "concave"),
        ("073-g_lego_duplo", 7307, "other"),
    ],
)
def test_known_ids_and_categories(name, obj_id, category):
    assert ycb.ycb_obj_id(name) == obj_id
    assert ycb.ycb_category(name) == category


def test_display_names():
    assert ycb.ycb_display_name("063-a_marbles") == "marbles"
    assert ycb.ycb_display_name("006_mustard_bottle") == "mustard bottle"


def test_unknown_name_is_a_clear_error():
    with pytest.raises(InputError, match="not a YCB model name"):
        ycb.ycb_category("999_unicorn")


@pytest.mark.parametrize(
    ("name", "method"),
    [
        ("002_master_chef_can", "as_is"),
        ("005_tomato_soup_can", "drop_slivers"),
        ("025_mug", "drop_slivers"),
        ("022_windex_bottle", "union"),
    ],
)
def test_repaired_models_are_watertight(name, method):
    mesh = ycb.load_ycb_model(name)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    assert 10_000 <= len(mesh.faces) <= 20_000
    assert ycb.ycb_repair_report(name).method == method
    # Metres: YCB objects are centimetres to decimetres across.
    assert 0.02 < float(np.max(mesh.extents)) < 0.35


def test_load_returns_independent_copies():
    first = ycb.load_ycb_model("004_sugar_box")
    first.apply_translation((1.0, 0.0, 0.0))
    second = ycb.load_ycb_model("004_sugar_box")
    assert second.bounds[1][0] < 0.5


def test_close_holes_repairs_a_punctured_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    punctured = sphere.copy()
    punctured.update_faces(np.arange(len(sphere.faces)) >= 4)
    assert not punctured.is_watertight
    closed, report = ycb.repair_watertight(punctured)
    assert report.method == "close_holes"
    assert closed.is_watertight
    assert closed.volume == pytest.approx(sphere.volume, rel=0.01)


def test_slivers_are_dropped_and_separate_shells_unioned():
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    overlapping = trimesh.creation.box((0.05, 0.05, 0.05))
    overlapping.apply_translation((0.025, 0.0, 0.0))
    sliver = trimesh.Trimesh([[0, 0, 0.2], [1e-4, 0, 0.2], [0, 1e-4, 0.2]], [[0, 1, 2], [0, 2, 1]], process=False)
    closed, report = ycb.repair_watertight(trimesh.util.concatenate([box, overlapping, sliver]))
    assert report.method == "union"
    assert report.dropped_components == 1
    assert closed.is_watertight
    assert closed.volume == pytest.approx(0.075 * 0.05 * 0.05, rel=1e-4)  # union, not the sum


def test_voxel_wrap_closes_an_open_tube():
    tube = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=48)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # remove both caps
    tube.remove_unreferenced_vertices()
    assert not tube.is_watertight
    wrapped = ycb.voxel_wrap(tube, pitch=0.004)
    assert wrapped.is_watertight
    assert wrapped.volume > 0
    # The wrap follows the surface: its bounding box is the tube's, grown by about a voxel.
    assert np.allclose(wrapped.bounds, tube.bounds, atol=0.006)


def test_cache_is_written_once(tmp_path, monkeypatch):
    monkeypatch.setenv("SCENECOMPLETE_CACHE", str(tmp_path))
    path = ycb.ycb_model_path("062_dice")
    assert path.is_relative_to(tmp_path / "ycb" / ycb.CACHE_VERSION)
    assert path.exists() and (path.parent / "062_dice.repair.json").exists()
    modified = path.stat().st_mtime_ns
    assert ycb.ycb_model_path("062_dice").stat().st_mtime_ns == modified
    assert trimesh.load_mesh(path).is_watertight


def test_stable_poses_rest_the_model_on_the_table():
    mesh = ycb.load_ycb_model("003_cracker_box")
    poses = ycb.ycb_stable_poses("003_cracker_box")
    assert 1 <= len(poses.probabilities) <= ycb.STABLE_POSE_LIMIT
    assert poses.probabilities.sum() == pytest.approx(1.0)
    assert np.all(np.diff(poses.probabilities) <= 1e-12), "most probable first"
    for transform in poses.transforms[:3]:
        rotation = transform[:3, :3]
        assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
        placed = mesh.copy()
        placed.apply_transform(transform)
        # Computed on a simplified hull: within a couple of millimetres of the plane.
        assert abs(placed.bounds[0][2]) < 0.003
        assert np.allclose(placed.center_mass[:2], 0.0, atol=1e-6)
    # A box lies on one of its big faces most often.
    first = mesh.copy()
    first.apply_transform(poses.transforms[0])
    assert first.extents[2] == pytest.approx(np.min(mesh.extents), abs=0.01)
