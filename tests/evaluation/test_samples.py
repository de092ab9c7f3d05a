"""Metrics of sampled scenes: best of N, diversity, fidelity, calibration pairs, robust GC."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scenecomplete.evaluation import sample_metrics, spearman
from scenecomplete.model import CameraIntrinsics

K = CameraIntrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5, width=160, height=120)
TABLE_Z = 0.6  # the table z = 0.6 in the camera frame (looking straight down at it); normal to the camera
TABLE = np.array([0.0, 0.0, -1.0, TABLE_Z])


def _box(depth_extent: float, x: float = 0.0) -> trimesh.Trimesh:
    """A 6 x 6 cm box whose top the camera sees at z = 0.5, reaching ``depth_extent`` down."""
    m = trimesh.creation.box((0.06, 0.06, depth_extent))
    m.apply_translation((x, 0.0, 0.5 + depth_extent / 2))
    return m


def _frame(truth: list[trimesh.Trimesh]):
    from scenecomplete.geometry.render import render_meshes

    view = render_meshes(truth, K)
    depth = np.where(view.mask, view.depth, TABLE_Z).astype(np.float64)
    masks = np.stack([view.instance == i for i in range(len(truth))])
    return depth, masks


def test_best_of_n_finds_the_sample_that_covers_the_truth():
    truth = [_box(0.1, -0.05), _box(0.04, 0.05)]
    depth, masks = _frame(truth)
    short = [_box(0.03, -0.05), _box(0.04, 0.05)]
    samples = [short, [_box(0.06, -0.05), _box(0.04, 0.05)], truth]
    out = sample_metrics(truth, masks, TABLE, samples, masks, [0.6, 0.0], depth, K, rng=0)
    assert out["samples"] == 3
    assert out["best_of_n_miou"] == pytest.approx(1.0, abs=0.02)
    assert out["best_of_n_miou"] > out["sample_miou"][0] + 0.3
    assert out["best_of_n_cd"] < out["sample_cd"][0]
    # The first object differs between samples, the second not at all.
    assert 0.1 < out["diversity"] < 0.5
    # Every sample shows the camera the same top faces: faithful, whatever its hidden depth.
    assert max(out["depth_disagreement"]) < 1e-3
    assert max(out["free_space"]) < 0.01
    calibration = {round(p["uncertainty"], 1): p["error"] for p in out["calibration"]}
    assert calibration[0.6] > 0.5 and calibration[0.0] < 0.05


def test_spearman_ranks():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(spearman([1, 2], [1, 2]))
