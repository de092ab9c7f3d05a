"""What a classical hypothesis assumes about the part of an object the camera did not see.

One view fixes an object's seen surface, its silhouette and the space in front of it; it says
nothing about how far the object reaches behind that surface, which symmetry or family its
hidden side follows, or how thick a wall is. A hypothesis is therefore a draw of those hidden
quantities from explicit priors (:class:`HiddenPrior`), and every draw is carved by the same
observation (free space, floor, observed surface) in the generator's finishing step, so all of
them agree with what was seen and differ only where nothing was.

Seed 0 is the generator's best guess (the default family and growth: today's hypothesis); every
later seed draws from the priors with its own random stream, odd seeds a hidden extent smaller
than seed 0's and even seeds a larger one, so the K seeds of an object are K draws on both sides
of the best guess rather than a fixed list of alternatives. Seeds 1 and 2 (:data:`LOCAL_SEEDS`)
keep seed 0's family and draw only the extent: they see the same visible surface as seed 0, so
they are the alternatives a sample that must agree with the observation can always take.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

FAMILY_WEIGHTS: Mapping[str, float] = {
    "auto": 3.0,
    "extrusion": 2.0,
    "runner_up": 1.5,
    "symmetry": 1.5,
    "superquadric": 1.5,
    "revolution": 1.0,
    "shell": 1.0,
    "visual_hull": 0.25,
}
"""Prior weight of each family for seeds after the first (relative; the default family leads).
The visual hull fills the whole silhouette cone up to the thickness prior: on the development
scenes its hypotheses held 4-36 times the true volume, so it is drawn rarely."""

SHRINK = {"grow": (0, 0), "grow_back": (-4, -1), "reach_scale": (0.6, 1.0)}
GROW = {"grow": (1, 2), "grow_back": (0, 3), "reach_scale": (1.0, 2.0)}
"""The two halves of the priors over the hidden extent, in voxels of growth (``grow``), voxels
along the viewing ray (``grow_back``; negative: peeled off the back) and the factor on the
thickness prior's reach (log-uniform). Odd seeds draw from the smaller half, even seeds from
the larger, so any K seeds hold hypotheses on both sides of seed 0: on the development scenes
seed 0 held 1.0-1.9 times the true volume of most objects, and every alternative drawn from one
prior over both sides came out larger still."""
ROUNDS = 3
"""Each family's alternatives (superquadric orientations, symmetry planes, wall thicknesses)."""
LOCAL_SEEDS = 2
"""Seeds 1..LOCAL_SEEDS keep seed 0's family and alternative and draw only the hidden extent
(seed 1 the smaller half, seed 2 the larger). A family change also moves the visible surface:
on the development scenes, when every smaller draw took another family, 8 of 112 passed
selection's fidelity gate, so the samples held hardly any object smaller than seed 0's."""


@dataclass(frozen=True)
class HiddenPrior:
    """One hypothesis's assumptions about the unseen part of an object.

    Attributes:
        family: the shape family that proposes the occupancy (``generate.FAMILIES``).
        round: which of the family's alternatives (orientation rank, plane rank, wall).
        grow: voxels the proposal's hidden side is grown by.
        grow_back: voxels the proposal is extended by along the camera's viewing ray
            (negative: voxels peeled off its back).
        reach_scale: factor on the local-thickness prior (how far a thin part reaches back).
    """

    family: str
    round: int
    grow: int
    grow_back: int
    reach_scale: float


def draw_prior(
    seed: int, families: Sequence[str], *, grow: int, grow_back: int, weights: Sequence[float] | None = None
) -> HiddenPrior:
    """The hidden-geometry assumptions of hypothesis ``seed`` (module docstring).

    Args:
        seed: the hypothesis's seed; 0 is the default hypothesis (``families[0]``, ``grow``,
            ``grow_back``, the prior's own reach); odd seeds draw a smaller hidden extent, even
            seeds a larger one (:data:`SHRINK`, :data:`GROW`); seeds up to :data:`LOCAL_SEEDS`
            keep the default family and its first alternative.
        families: the families to draw from, the default first.
        grow, grow_back: the defaults of seed 0.
        weights: relative prior weight of each family (default: :data:`FAMILY_WEIGHTS`).
    """
    if seed == 0:
        return HiddenPrior(families[0], 0, grow, grow_back, 1.0)
    rng = np.random.default_rng([seed, 15])
    if weights is None:
        weights = [FAMILY_WEIGHTS.get(name, 1.0) for name in families]
    p = np.asarray(weights, dtype=np.float64)
    family = families[int(rng.choice(len(families), p=p / p.sum()))]
    round_ = int(rng.integers(ROUNDS))
    if seed <= LOCAL_SEEDS:  # drawn all the same, so the extent below is the one this seed drew before
        family, round_ = families[0], 0
    half = SHRINK if seed % 2 else GROW
    grown = int(rng.integers(int(half["grow"][0]), int(half["grow"][1]) + 1))
    back = int(rng.integers(int(half["grow_back"][0]), int(half["grow_back"][1]) + 1))
    low, high = np.log(half["reach_scale"])
    return HiddenPrior(family, round_, grown, back, float(np.exp(rng.uniform(low, high))))
