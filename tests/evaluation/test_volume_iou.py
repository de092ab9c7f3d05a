"""MIoU and per-object IoU against analytic overlaps."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.errors import InputError
from scenecomplete.evaluation import contains, object_iou, per_object_iou, volume_iou

N = 200_000


def _box(size, centre=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(np.broadcast_to(np.asarray(size, dtype=float), (3,)))
    m.apply_translation(centre)
    return m


def _within(result, truth, k=4.0):
    assert abs(result.iou - truth) <= k * result.stderr + 1e-12, (result.iou, truth, result.stderr)


def test_offset_boxes_match_analytic_overlap():
    a, d = 0.1, 0.03
    res = volume_iou([_box(a)], [_box(a, (d, 0, 0))], n_samples=N, rng=1)
    truth = (a - d) / (a + d)
    _within(res, truth)
    assert 0 < res.stderr < 0.005
    assert res.volume_gt == pytest.approx(a**3, rel=0.02)
    assert res.volume_intersection == pytest.approx((a - d) * a * a, rel=0.02)


def test_inscribed_sphere_in_cube():
    r = 0.05
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=r)  # vertices on the sphere: inside the cube
    res = volume_iou([_box(2 * r)], [sphere], n_samples=N, rng=2)
    _within(res, sphere.volume / (2 * r) ** 3)


def test_half_sphere_overlap():
    r = 0.04
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=r)  # symmetric under z -> -z
    slab = _box((0.2, 0.2, 0.1), (0, 0, -0.05))  # its top face is z = 0
    res = volume_iou([slab], [sphere], n_samples=N, rng=3)
    half = sphere.volume / 2
    _within(res, half / (slab.volume + half))


def test_disjoint_is_zero_and_identical_is_one():
    gt = [_box(0.05)]
    far = volume_iou(gt, [_box(0.05, (0.2, 0, 0))], n_samples=50_000, rng=0)
    assert far.iou == 0.0 and far.stderr == 0.0 and far.n_intersection == 0
    same = volume_iou(gt, [_box(0.05)], n_samples=50_000, rng=0)
    assert same.iou == 1.0 and same.stderr == 0.0


def test_overlapping_recon_parts_count_once():
    # Two interpenetrating recon boxes whose union is exactly the GT box.
    gt = [_box((0.1, 0.05, 0.05))]
    rec = [_box((0.07, 0.05, 0.05), (-0.015, 0, 0)), _box((0.07, 0.05, 0.05), (0.015, 0, 0))]
    res = volume_iou(gt, rec, n_samples=N, rng=4)
    assert res.iou > 0.999
    # and a union of several GT boxes against one recon
    res2 = volume_iou(rec, gt, n_samples=N, rng=4)
    assert res2.iou > 0.999


def test_empty_reconstruction_scores_zero():
    res = volume_iou([_box(0.05)], [], n_samples=10_000, rng=0)
    assert res.iou == 0.0 and res.volume_recon == 0.0


def test_deterministic_given_seed():
    gt, rec = [_box(0.1)], [_box(0.1, (0.02, 0.01, 0))]
    a = volume_iou(gt, rec, n_samples=20_000, rng=7)
    b = volume_iou(gt, rec, n_samples=20_000, rng=np.random.default_rng(7))
    c = volume_iou(gt, rec, n_samples=20_000, rng=8)
    assert a == b
    assert a.iou != c.iou


def test_object_iou_and_pairs():
    a, d = 0.08, 0.02
    gt = [_box(a), _box(a, (0.5, 0, 0))]
    rec = [_box(a, (0.5 + d, 0, 0)), _box(a, (0, d, 0))]
    truth = (a - d) / (a + d)
    res = per_object_iou(gt, rec, [(0, 1), (1, 0)], n_samples=N, rng=5)
    assert len(res) == 2
    for r in res:
        _within(r, truth)
    one = object_iou(gt[0], rec[1], n_samples=N, rng=5)
    _within(one, truth)


def test_contains_matches_analytic_sphere():
    r = 0.05
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=r)
    pts = np.random.default_rng(0).uniform(-0.06, 0.06, size=(20_000, 3))
    inside = contains(sphere, pts)
    rad = np.linalg.norm(pts, axis=1)
    clear = (rad < 0.98 * r) | (rad > r)  # avoid the thin shell between facets and the sphere
    assert np.array_equal(inside[clear], rad[clear] < r)


def test_rejects_bad_inputs():
    with pytest.raises(InputError, match="gt_meshes"):
        volume_iou([], [_box(0.1)])
    open_mesh = _box(0.1)
    open_mesh = trimesh.Trimesh(open_mesh.vertices, open_mesh.faces[:-1], process=False)
    with pytest.raises(InputError, match=r"recon_meshes\[0\].*not closed"):
        volume_iou([_box(0.1)], [open_mesh])
    with pytest.raises(InputError, match="n_samples"):
        volume_iou([_box(0.1)], [_box(0.1)], n_samples=0)
    with pytest.raises(InputError, match="sequence"):
        volume_iou(_box(0.1), [_box(0.1)])
    with pytest.raises(InputError, match=r"pairs\[0\]"):
        per_object_iou([_box(0.1)], [_box(0.1)], [(0, 3)])


def test_rejects_inward_winding_and_bad_rng():
    inverted = _box(0.1)
    inverted = trimesh.Trimesh(inverted.vertices, inverted.faces[:, ::-1], process=False)
    with pytest.raises(InputError, match=r"gt_meshes\[0\].*inward"):
        volume_iou([inverted], [_box(0.1)])
    with pytest.raises(InputError, match="rng"):
        volume_iou([_box(0.1)], [_box(0.1)], rng=-1)
    with pytest.raises(InputError, match="rng"):
        volume_iou([_box(0.1)], [_box(0.1)], rng="seed")
