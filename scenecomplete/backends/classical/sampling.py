"""Posterior weights of hypotheses and joint scene samples drawn from the scene score.

The scene score ``S(c)`` of a choice ``c`` (one hypothesis per object; see :mod:`.select`) is
read as an unnormalised log-posterior at a temperature ``T``: ``p(c) ∝ exp(S(c) / T)``.

- **Weight of a hypothesis**: ``p(h | the others at the selected scene)``, a softmax over the
  object's hypotheses of their reported scores (which differ from the scene score by a constant
  per object), so the weights of one object sum to 1.
- **Joint samples**: the first is the selected scene (the arg-max: top-1 stays the default);
  the others come from a Gibbs sampler started there, each object in turn redrawn from
  ``p(h | the others)``, with a few sweeps between draws. A hypothesis that would sink into
  another object (penetration above ``max_penetration``) or float above every support
  (floating above ``max_floating``) is not drawn unless the object holds it already, so every
  sample is a physically plausible scene; nor is one outside its object's ``faithful`` set (the
  hypotheses that explain the seen depth about as well as the selected one), so every sample
  agrees with the observation. Only scenes not drawn before are kept (a repeat adds
  nothing to a set of alternatives); each kept scene's weight is ``exp(S / T)`` normalised over
  the kept set.

Randomness comes from one generator seeded by the configuration, so a rerun draws the same set.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

Conditional = Callable[[int, int, dict[int, int]], dict[str, float]]
"""``(object, hypothesis, choice) -> parts`` with ``score``, ``penetration`` and ``floating``."""


@dataclass(frozen=True)
class SceneSamples:
    """Drawn scenes: ``choices[k]`` maps object -> position of its hypothesis (0-based, in the
    selector's list), ``scores[k]`` is the scene score, ``weights[k]`` its normalised weight."""

    choices: tuple[dict[int, int], ...]
    scores: tuple[float, ...]
    weights: tuple[float, ...]


def softmax(scores: Sequence[float], temperature: float) -> np.ndarray:
    """``(N,)`` weights ``exp(s / T)`` normalised to sum to 1 (stable for any scale)."""
    values = np.asarray(scores, dtype=np.float64) / temperature
    values = np.exp(values - values.max())
    return values / values.sum()


def draw_scenes(
    objects: Sequence[int],
    counts: dict[int, int],
    selected: dict[int, int],
    conditional: Conditional,
    total: Callable[[dict[int, int]], float],
    *,
    samples: int,
    temperature: float,
    sweeps: int,
    max_penetration: float,
    max_floating: float,
    seed: int,
    faithful: dict[int, set[int]] | None = None,
    attempts_per_sample: int = 20,
) -> SceneSamples:
    """Up to ``samples`` distinct scenes, the selected one first (module docstring).

    ``faithful`` maps an object to the positions of the hypotheses a sample may give it (None:
    all); the selected hypothesis is always allowed.
    """
    rng = np.random.default_rng(seed)
    kept = [dict(selected)]
    seen = {_key(selected, objects)}
    current = dict(selected)
    for _ in range(max(0, samples - 1) * attempts_per_sample):
        if len(kept) >= samples:
            break
        for _ in range(sweeps):
            for i in objects:
                allowed = None if faithful is None else faithful.get(i, set()) | {selected[i]}
                current[i] = _redraw(
                    i, counts[i], current, conditional, rng, temperature, max_penetration, max_floating, allowed
                )
        key = _key(current, objects)
        if key not in seen:
            seen.add(key)
            kept.append(dict(current))
    scores = [total(choice) for choice in kept]
    return SceneSamples(tuple(kept), tuple(float(s) for s in scores), tuple(float(w) for w in softmax(scores, temperature)))


FIDELITY_TERMS = ("depth_error", "surface_in_free_space", "volume_in_free_space")
"""The selection's terms that measure disagreement with what the camera saw (lower is better)."""


def faithful_set(terms: Sequence[dict[str, float]], selected: int, tolerance: float) -> set[int]:
    """Positions of an object's hypotheses whose :data:`FIDELITY_TERMS` are at most
    ``tolerance`` (relative, plus 0.01) worse than those of the selected hypothesis."""
    best = terms[selected]
    return {
        h for h, own in enumerate(terms)
        if all(own[name] <= best[name] * (1.0 + tolerance) + 0.01 for name in FIDELITY_TERMS)
    }


def _redraw(
    i: int,
    count: int,
    current: dict[int, int],
    conditional: Conditional,
    rng: np.random.Generator,
    temperature: float,
    max_penetration: float,
    max_floating: float,
    faithful: set[int] | None,
) -> int:
    candidates = [h for h in range(count) if faithful is None or h in faithful or h == current[i]]
    parts = {h: conditional(i, h, current) for h in candidates}
    options = [
        h for h in candidates
        if h == current[i] or (parts[h]["penetration"] <= max_penetration and parts[h]["floating"] <= max_floating)
    ]
    weights = softmax([parts[h]["score"] for h in options], temperature)
    return int(options[int(rng.choice(len(options), p=weights))])


def _key(choice: dict[int, int], objects: Sequence[int]) -> tuple[int, ...]:
    return tuple(choice[i] for i in objects)
