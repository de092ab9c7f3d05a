"""Antipodal sampler, gripper collision model and the GC metric."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

import scenecomplete.evaluation.collision as collision_mod
from scenecomplete.errors import InputError
from scenecomplete.evaluation import (
    CollisionScene,
    Grasps,
    GraspSamplerConfig,
    GripperConfig,
    grasp_collision,
    gripper_boxes,
    sample_antipodal_grasps,
)
from scenecomplete.evaluation.grasps import AnyOfScenes

TABLE = np.array([0.0, 0.0, 1.0, 0.0])  # z = 0, normal up


def _box(size, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(np.broadcast_to(np.asarray(size, dtype=float), (3,)))
    m.apply_translation(centre)
    return m


def _scene():
    cyl = trimesh.creation.cylinder(radius=0.025, height=0.1, sections=48)
    cyl.apply_translation((0.15, 0.0, 0.05))
    return [_box((0.05, 0.06, 0.1), (0, 0, 0.05)), cyl, _box(0.04, (-0.12, 0.06, 0.02))]


def _one(opening=0.06, depth=0.02) -> Grasps:
    return Grasps.from_poses(np.zeros(3), np.eye(3), opening, depth)


# ---------------------------------------------------------------- sampler


def test_grasps_on_a_box_are_antipodal():
    size = np.array([0.04, 0.05, 0.12])
    box = _box(size)
    mu = 0.5
    g = sample_antipodal_grasps([box], None, config=GraspSamplerConfig(n_grasps=40, friction_coef=mu), rng=0)
    assert len(g) == 40
    half = size / 2
    for c, rot, opening in zip(g.contacts, g.rotations, g.openings, strict=True):
        on = np.isclose(np.abs(c), half, atol=1e-6)  # (2, 3): which face each contact is on
        assert on.any(axis=1).all()
        k = int(np.flatnonzero(on[0])[0])
        assert on[1, k] and np.sign(c[0, k]) == -np.sign(c[1, k]), "contacts on opposite faces"
        assert abs(c[1, k] - c[0, k]) == pytest.approx(size[k], abs=1e-6), "width along the face normal"
        assert k in (0, 1), "the 0.12 m side does not fit the 0.08 m gripper"
        axis = rot[:, 1]
        assert abs(axis[k]) >= np.cos(np.arctan(mu)) - 1e-9, "closing axis inside the friction cone"
        assert opening == pytest.approx(np.linalg.norm(c[1] - c[0]) + 2 * 0.005)
        assert opening <= 0.08 + 1e-12
        assert rot.T @ rot == pytest.approx(np.eye(3), abs=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
    assert not CollisionScene([box]).grasps_collide(g, GripperConfig()).any()


def test_sampler_is_deterministic():
    a = sample_antipodal_grasps(_scene(), TABLE, config=GraspSamplerConfig(n_grasps=10), rng=3)
    b = sample_antipodal_grasps(_scene(), TABLE, config=GraspSamplerConfig(n_grasps=10), rng=3)
    c = sample_antipodal_grasps(_scene(), TABLE, config=GraspSamplerConfig(n_grasps=10), rng=4)
    assert np.array_equal(a.centres, b.centres) and np.array_equal(a.rotations, b.rotations)
    assert not np.array_equal(a.centres, c.centres)


def test_too_wide_object_yields_no_grasp():
    cube = _box(0.2, (0, 0, 0.1))
    res = grasp_collision([cube], [cube], TABLE, config=GraspSamplerConfig(max_candidates=500))
    assert res.n_found == 0 and np.isnan(res.gc) and res.n_requested == 40


# ---------------------------------------------------------------- collision model


def test_gripper_box_layout():
    c, rot, h = gripper_boxes(_one(0.06, 0.02), GripperConfig())
    assert c.shape == (1, 4, 3) and h.shape == (1, 4, 3) and rot.shape == (1, 3, 3)
    lo, hi = c[0] - h[0], c[0] + h[0]
    np.testing.assert_allclose(lo[0], [-0.03, -0.04, -0.01], atol=1e-12)  # left finger
    np.testing.assert_allclose(hi[1], [0.02, 0.04, 0.01], atol=1e-12)  # right finger
    np.testing.assert_allclose([lo[2, 0], hi[2, 0]], [-0.05, -0.03], atol=1e-12)  # palm
    np.testing.assert_allclose([lo[3, 0], hi[3, 0]], [-0.10, -0.05], atol=1e-12)  # approach box


@pytest.mark.parametrize(
    "centre, size, collides",
    [
        ((0.0, -0.035, 0.0), 0.008, True),  # inside the left finger
        ((0.01, 0.045, 0.0), 0.012, True),  # grazing the right finger's outer face
        ((0.0, 0.0, 0.0), 0.04, False),  # between the fingers, 5 mm clear of each
        ((-0.04, 0.0, 0.0), 0.01, True),  # in the palm
        ((-0.07, 0.02, 0.0), 0.01, True),  # in the approach box
        ((0.0, 0.0, 0.03), 0.02, False),  # above the hand
        ((0.0, 0.0, 0.0), 0.5, True),  # the whole hand buried in an object (containment)
    ],
)
def test_grasp_collision_against_obstacles(centre, size, collides):
    scene = CollisionScene([_box(size, centre)])
    assert scene.grasps_collide(_one(), GripperConfig())[0] == collides


def test_approach_box_can_be_disabled():
    scene = CollisionScene([_box(0.01, (-0.07, 0.02, 0.0))])
    assert not scene.grasps_collide(_one(), GripperConfig(approach_length=0.0))[0]


def test_table_half_space():
    g = _one()
    assert CollisionScene([], np.array([0, 0, 1.0, 0.005])).grasps_collide(g, GripperConfig())[0]
    assert not CollisionScene([], np.array([0, 0, 1.0, 0.0105])).grasps_collide(g, GripperConfig())[0]


def _lp_intersects(tet: trimesh.Trimesh, c, R, h) -> bool:
    """Independent check: the box and the convex tetrahedron share a point (a feasible LP)."""
    normals = tet.face_normals
    a_tet, b_tet = normals, np.einsum("ij,ij->i", normals, tet.triangles[:, 0])
    a_box = np.vstack([R.T, -R.T])
    b_box = np.concatenate([h + R.T @ c, h - R.T @ c])
    res = linprog(
        np.zeros(3),
        A_ub=np.vstack([a_tet, a_box]),
        b_ub=np.concatenate([b_tet, b_box]),
        bounds=[(None, None)] * 3,
        method="highs",
    )
    return res.status == 0


@pytest.mark.parametrize("max_splits", [0, 12])
def test_box_collision_matches_linear_programming(monkeypatch, max_splits):
    monkeypatch.setattr(collision_mod, "_MAX_SPLITS", max_splits)  # 0: pure SAT path
    rng = np.random.default_rng(0)
    agree = hits = 0
    n = 150
    for k in range(n):
        scale = [0.02, 0.1, 0.005][k % 3]  # similar, large (contains boxes), small (inside boxes)
        tet = trimesh.convex.convex_hull(rng.normal(size=(4, 3)) * scale)
        c = rng.normal(size=3) * 0.03
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        h = rng.uniform(0.003, 0.03, size=3)
        got = CollisionScene([tet]).boxes_collide(c[None], R[None], h[None])[0]
        want = _lp_intersects(tet, c, R, h)
        agree += got == want
        hits += want
    assert agree == n
    assert 0.2 * n < hits < 0.8 * n  # the cases are not all one-sided


# ---------------------------------------------------------------- GC


def test_gc_of_ground_truth_is_zero():
    gt = _scene()
    res = grasp_collision(gt, gt, TABLE, rng=0)
    assert res.n_found == 40
    assert res.gc == 0.0 and res.n_colliding == 0


def test_gc_of_shrunken_reconstruction_is_high():
    gt = _scene()
    rec = []
    for m in gt:
        r = m.copy()
        c = r.bounds.mean(axis=0)
        r.apply_translation(-c)
        r.apply_scale(0.6)
        r.apply_translation(c)
        rec.append(r)
    res = grasp_collision(gt, rec, TABLE, config=GraspSamplerConfig(n_grasps=20), rng=0)
    assert res.n_found == 20
    assert res.gc >= 90.0


def test_gc_counts_the_table():
    # A reconstruction that believes the table is 3 cm lower: grasps reaching under the real table
    # top collide with the GT table even though the object is exact.
    gt = [_box((0.04, 0.04, 0.03), (0, 0, 0.015))]
    res = grasp_collision(
        gt,
        gt,
        TABLE,
        recon_table_plane=np.array([0, 0, 1.0, 0.03]),
        config=GraspSamplerConfig(n_grasps=20),
        rng=1,
    )
    assert res.n_found == 20 and res.gc > 0


def test_rejects_bad_config():
    with pytest.raises(InputError, match="depth_max"):
        sample_antipodal_grasps([_box(0.04)], None, config=GraspSamplerConfig(depth_max=0.06))
    with pytest.raises(InputError, match="table_plane"):
        grasp_collision([_box(0.04)], [_box(0.04)], np.array([0.0, 0, 0, 1]))


def test_robust_grasps_avoid_what_any_sample_fills():
    # The truth reaches 6 cm further back than the top-1 scene; one sample of three has it right.
    gt = [_box((0.04, 0.12, 0.05), (0, 0.03, 0.025))]
    top = [_box((0.04, 0.06, 0.05), (0, 0.0, 0.025))]
    samples = [top, [_box((0.04, 0.08, 0.05), (0, 0.01, 0.025))], gt]
    config = GraspSamplerConfig(n_grasps=30)
    plain = grasp_collision(gt, top, TABLE, config=config, rng=3)
    robust = grasp_collision(gt, top, TABLE, config=config, rng=3, sample_meshes=samples)
    assert plain.n_found == robust.n_found == 30
    assert plain.gc > 20.0
    assert robust.gc == 0.0
    for sample in samples:
        assert not CollisionScene(sample, TABLE).grasps_collide(robust.grasps, GripperConfig()).any()


def test_any_of_scenes_needs_a_scene():
    with pytest.raises(InputError, match="at least one scene"):
        AnyOfScenes([])
