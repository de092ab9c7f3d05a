"""Joint scene samples drawn from a scene score (a synthetic score, so the draw is checkable)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from scenecomplete.backends.classical.sampling import draw_scenes, softmax

UNARY = {0: [2.0, 1.5, 1.4, 0.0], 1: [1.0, 0.9, 0.8]}
CLASH = {(2, 2): 0.5}  # object 0's hypothesis 2 sinks into object 1's hypothesis 2


def conditional(i: int, h: int, choice: dict[int, int]) -> dict[str, float]:
    trial = {**choice, i: h}
    penetration = CLASH.get((trial[0], trial[1]), 0.0)
    return {"score": UNARY[i][h] - 3.0 * penetration, "penetration": penetration, "floating": 0.0}


def total(choice: dict[int, int]) -> float:
    return UNARY[0][choice[0]] + UNARY[1][choice[1]] - 3.0 * CLASH.get((choice[0], choice[1]), 0.0)


def draw(**options):
    settings = {"samples": 6, "temperature": 1.0, "sweeps": 2, "max_penetration": 0.05, "max_floating": 0.34, "seed": 0}
    return draw_scenes([0, 1], {0: 4, 1: 3}, {0: 0, 1: 0}, conditional, total, **{**settings, **options})


def test_the_first_sample_is_the_selected_scene_and_the_rest_are_distinct():
    drawn = draw()
    assert drawn.choices[0] == {0: 0, 1: 0}
    assert len(drawn.choices) == 6
    assert len({tuple(c.values()) for c in drawn.choices}) == 6
    assert sum(drawn.weights) == pytest.approx(1.0)
    assert list(drawn.weights) == pytest.approx(softmax(drawn.scores, 1.0).tolist())
    assert drawn.scores == tuple(total(c) for c in drawn.choices)


def test_no_sample_holds_an_interpenetrating_pair():
    drawn = draw(samples=11)
    assert all(CLASH.get((c[0], c[1]), 0.0) == 0.0 for c in drawn.choices)
    assert len(drawn.choices) == 11  # every other combination of the 12 is found


def test_a_draw_is_reproducible_and_follows_the_score():
    assert draw().choices == draw().choices
    # Hot: every allowed combination is about equally likely; cold: the draw stays near the best.
    counts = {}
    for seed in range(40):
        for choice in draw(samples=2, temperature=0.05, seed=seed).choices[1:]:
            counts[tuple(choice.values())] = counts.get(tuple(choice.values()), 0) + 1
    best_other = max(counts, key=counts.get)
    assert best_other in {(1, 0), (0, 1)}  # the second-best scenes


def test_softmax_is_stable_and_normalised():
    weights = softmax([1000.0, 999.0], 1.0)
    assert weights.sum() == pytest.approx(1.0)
    assert weights[0] / weights[1] == pytest.approx(np.e)
    assert len(list(itertools.chain(softmax([0.0], 0.5)))) == 1


def test_samples_keep_to_each_objects_faithful_hypotheses():
    drawn = draw(samples=12, faithful={0: {1}, 1: {2}})
    assert {c[0] for c in drawn.choices} <= {0, 1} and {c[1] for c in drawn.choices} <= {0, 2}
    assert len(drawn.choices) == 4  # the selected scene and the three other faithful combinations


def test_the_faithful_set_is_within_the_tolerance_of_the_selected_hypothesis():
    from scenecomplete.backends.classical.sampling import faithful_set

    def terms(depth_error, surface=0.0, volume=0.0):
        return {"depth_error": depth_error, "surface_in_free_space": surface, "volume_in_free_space": volume}

    group = [terms(0.10), terms(0.115), terms(0.13), terms(0.10, surface=0.05), terms(0.05)]
    assert faithful_set(group, 0, 0.1) == {0, 1, 4}
    assert faithful_set(group, 0, 1.0) == {0, 1, 2, 4}
