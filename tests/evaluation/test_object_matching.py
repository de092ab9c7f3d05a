"""Pairing reconstructed objects with GT objects."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from scenecomplete.errors import InputError
from scenecomplete.evaluation import mask_iou_matrix, match_by_centroids, match_by_masks


def _rect(shape, y0, y1, x0, x1):
    m = np.zeros(shape, dtype=bool)
    m[y0:y1, x0:x1] = True
    return m


def test_iou_matrix_matches_loops():
    rng = np.random.default_rng(0)
    g = rng.random((3, 20, 30)) > 0.6
    r = rng.random((4, 20, 30)) > 0.5
    m = mask_iou_matrix(g, r)
    for i, j in itertools.product(range(3), range(4)):
        inter = np.logical_and(g[i], r[j]).sum()
        union = np.logical_or(g[i], r[j]).sum()
        assert m[i, j] == pytest.approx(inter / union)


def test_masks_pair_permuted_objects_and_report_unmatched():
    s = (40, 60)
    gt = [_rect(s, 0, 10, 0, 10), _rect(s, 20, 30, 20, 30), _rect(s, 0, 10, 40, 50)]
    rec = [_rect(s, 21, 31, 20, 30), _rect(s, 1, 10, 0, 10), _rect(s, 30, 40, 50, 60)]
    m = match_by_masks(gt, rec)
    assert m.pairs == ((0, 1), (1, 0))
    assert m.unmatched_gt == (2,) and m.unmatched_recon == (2,)
    assert m.scores[0] == pytest.approx(0.9)
    assert m.method == "mask_iou"


def test_min_iou_threshold():
    s = (20, 20)
    gt = [_rect(s, 0, 10, 0, 10)]
    rec = [_rect(s, 0, 10, 9, 19)]  # IoU 10 / 190
    assert match_by_masks(gt, rec).pairs == ()
    assert match_by_masks(gt, rec, min_iou=0.05).pairs == ((0, 0),)


def test_mask_assignment_is_optimal():
    rng = np.random.default_rng(1)
    g = rng.random((4, 12, 12)) > 0.5
    r = rng.random((4, 12, 12)) > 0.5
    iou = mask_iou_matrix(g, r)
    m = match_by_masks(g, r, min_iou=1e-6)
    best = max(sum(iou[i, p[i]] for i in range(4)) for p in itertools.permutations(range(4)))
    assert sum(m.scores) == pytest.approx(best)


def test_centroids_beat_greedy_and_respect_max_distance():
    gt = np.array([[0.0, 0, 0], [0.03, 0, 0]])
    rec = np.array([[0.02, 0, 0], [0.045, 0, 0], [1.0, 0, 0]])
    # Greedy would take (1, 0) at 0.01 and then (0, 1) at 0.045; optimal is 0.02 + 0.015.
    m = match_by_centroids(gt, rec)
    assert m.pairs == ((0, 0), (1, 1))
    assert m.scores == pytest.approx((0.02, 0.015))
    assert m.unmatched_recon == (2,)
    far = match_by_centroids(gt, rec, max_distance=0.012)
    assert far.pairs == ((1, 0),) and far.unmatched_gt == (0,)


def test_empty_sides():
    m = match_by_centroids(np.zeros((0, 3)), np.zeros((2, 3)))
    assert m.pairs == () and m.unmatched_recon == (0, 1)


def test_rejects_mismatched_masks():
    with pytest.raises(InputError, match="recon_masks"):
        match_by_masks(np.zeros((1, 4, 4), bool), np.zeros((1, 5, 4), bool))
    with pytest.raises(InputError, match="min_iou"):
        match_by_masks(np.zeros((1, 4, 4), bool), np.zeros((1, 4, 4), bool), min_iou=-1)
