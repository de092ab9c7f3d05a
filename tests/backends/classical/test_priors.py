"""Hidden-geometry priors of the classical generator: seed 0 is the default, later seeds draw."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.generate import ClassicalGenerateConfig
from scenecomplete.backends.classical.priors import GROW, LOCAL_SEEDS, SHRINK, draw_prior
from scenecomplete.evaluation import free_space_mask
from tests.backends.classical.test_generate import BOX, box_scene, generator, occupied, request_for  # noqa: F401

FAMILIES = ("auto", "extrusion", "runner_up", "symmetry", "revolution", "visual_hull")


def test_seed0_is_the_default_hypothesis():
    prior = draw_prior(0, FAMILIES, grow=1, grow_back=0)
    assert (prior.family, prior.round, prior.grow, prior.grow_back, prior.reach_scale) == ("auto", 0, 1, 0, 1.0)


def test_later_seeds_draw_every_prior_on_both_sides_of_seed0():
    priors = {seed: draw_prior(seed, FAMILIES, grow=1, grow_back=0) for seed in range(1, 81)}
    assert {p.family for p in priors.values()} == set(FAMILIES)
    assert len({p.round for p in priors.values()}) == 3
    for seed, prior in priors.items():
        half = SHRINK if seed % 2 else GROW
        assert half["grow"][0] <= prior.grow <= half["grow"][1]
        assert half["grow_back"][0] <= prior.grow_back <= half["grow_back"][1]
        assert half["reach_scale"][0] <= prior.reach_scale <= half["reach_scale"][1]
    assert {p.grow_back for p in priors.values()} == set(range(SHRINK["grow_back"][0], GROW["grow_back"][1] + 1))
    assert priors == {seed: draw_prior(seed, FAMILIES, grow=1, grow_back=0) for seed in range(1, 81)}


def test_the_first_seeds_after_0_keep_its_family_and_differ_only_in_extent():
    local = [draw_prior(seed, FAMILIES, grow=1, grow_back=0) for seed in range(1, LOCAL_SEEDS + 1)]
    assert [(p.family, p.round) for p in local] == [("auto", 0)] * LOCAL_SEEDS
    smaller, larger = local[0], local[1]
    assert smaller.grow_back < 0 and smaller.grow == 0 and smaller.reach_scale <= 1.0
    assert larger.grow_back >= 0 and larger.grow >= 1 and larger.reach_scale >= 1.0


def test_family_weights_choose_what_later_seeds_draw():
    later = range(LOCAL_SEEDS + 1, 30)
    only_second = [draw_prior(seed, FAMILIES, grow=1, grow_back=0, weights=(0, 1, 0, 0, 0, 0)) for seed in later]
    assert {p.family for p in only_second} == {"extrusion"}
    assert draw_prior(0, FAMILIES, grow=1, grow_back=0, weights=(0, 1, 0, 0, 0, 0)).family == "auto"


def test_family_weights_need_one_per_family():
    with pytest.raises(ValueError, match="one non-negative weight per family"):
        ClassicalGenerateConfig(family_weights=(1.0, 2.0))


def test_hypotheses_agree_on_what_was_seen_and_differ_behind_it(generator, box_scene):  # noqa: F811
    given = request_for(box_scene)
    meshes = [generator.generate(given, seed=s).mesh for s in range(6)]
    observed = given.points[:: max(1, len(given.points) // 2000)]
    frame = given.context.frame
    for mesh in meshes:
        # Every hypothesis keeps the seen surface: the observed points lie on or in it.
        distance = np.asarray(mesh.nearest.signed_distance(observed))
        assert np.mean(np.abs(distance) < 0.006) > 0.9
        # Hardly any volume where the camera saw empty space (the evaluation's own test).
        points = np.random.default_rng(0).uniform(mesh.bounds[0], mesh.bounds[1], (20000, 3))
        inside = points[occupied(mesh, points)]
        assert free_space_mask(inside, frame.depth, frame.intrinsics, 0.01).mean() < 0.02
    low = np.min([m.bounds[0] for m in meshes], axis=0)
    high = np.max([m.bounds[1] for m in meshes], axis=0)
    points = np.random.default_rng(0).uniform(low, high, (40000, 3))
    inside = np.stack([occupied(m, points) for m in meshes])
    ious = [(inside[0] & inside[k]).sum() / (inside[0] | inside[k]).sum() for k in range(1, 6)]
    assert min(ious) < 0.85  # the hidden side differs between draws
    assert len({round(m.volume * 1e7) for m in meshes}) == 6
