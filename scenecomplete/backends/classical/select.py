"""Classical hypothesis selection: score every placed hypothesis against the observation and
choose the scene jointly across objects.

Evidence per hypothesis (each a number in ``[0, 1]``; the score is their weighted sum):

- ``depth_inlier`` (reward): share of the object's visible, measured pixels where the rendered
  mesh lies within ``depth_tolerance`` of the measured depth.
- ``depth_error`` (penalty): robust mean absolute depth error over the same pixels, a missed
  pixel counting as ``depth_truncation``, divided by ``depth_truncation``.
- ``surface_in_free_space`` (penalty): share of the rendered pixels where the camera saw past
  the rendered surface (measured depth > rendered depth + ``free_space_margin``): the surface is
  in front of what was seen, inside the object's mask (an inflated front) or outside it (a
  silhouette spilling onto the table or background).
- ``volume_in_free_space`` (penalty): share of the mesh's volume (a regular grid of inside
  points) that the camera saw empty, by the same test.
- ``silhouette_iou`` (reward): overlap of the render and the visible mask, where rendered
  pixels outside the mask count against it only if they are seen through (not hidden behind
  something nearer). The amodal mask is not part of the selector's input, so "outside the
  amodal mask" is judged by visibility instead.
- ``below_table`` (penalty): share of the volume below the table plane.
- ``penetration`` (penalty, couples objects): for each other object's chosen hypothesis, the
  intersection volume over the smaller of the two volumes (inside tests of grid points).
- ``floating`` (penalty, couples objects): the gap between the mesh's bottom and its nearest
  support (the table, or another object's chosen hypothesis), past ``support_tolerance``, in
  units of ``support_gap_scale``, capped at 1.

Joint choice: the scene score is the sum of every object's unary terms, every pair's
penetration once, and every object's floating term. When the number of combinations is at most
``exhaustive_limit`` all are tried; otherwise iterated conditional modes (start from each
object's best unary hypothesis, then choose each object's best hypothesis given the others'
current choice, sweep until nothing changes or ``max_sweeps``).

The reported score of hypothesis ``h`` of object ``i`` is the scene score with ``i`` set to ``h``
and the others at their final choice, less the part that does not depend on ``h``: its own
terms, its penetration with the others, and the support it gives the others
(``supports_others``: how much less the others float because it is there). Ranking by it is
ranking by the scene score. Each hypothesis's terms also record ``unary`` (the weighted sum of
the unary terms), ``score``, ``registration_fitness`` and ``volume`` (m^3).

Weights and samples (:mod:`.sampling`): each hypothesis's posterior weight is the softmax of
the reported scores of its object at ``temperature`` (recorded as the term ``weight``), and
``samples`` complete scenes are drawn from ``exp(scene score / temperature)``, the selected
scene first, each object only among the hypotheses that explain the seen depth and free space
about as well as its selected one (``sample_fidelity``).

Known limit: every term looks at what the camera saw, so among hypotheses that all agree with
the observation (a generator that carves by free space makes them so) the one that fits the
visible surface most tightly wins, whatever its hidden part looks like.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np
from pydantic import Field

from scenecomplete.backends.classical.sampling import draw_scenes, faithful_set, softmax
from scenecomplete.errors import SceneCompleteError
from scenecomplete.geometry.render import MeshRaycaster
from scenecomplete.model import CameraIntrinsics
from scenecomplete.stages.contracts import Candidate, SceneContext, SceneSample, Selection
from scenecomplete.stages.registry import BackendConfig


class SelectionError(SceneCompleteError, ValueError):
    """The candidates do not fit the scene (unknown object, duplicate hypothesis)."""


class ClassicalSelectConfig(BackendConfig):
    """Render-and-compare scoring with physical plausibility terms; joint choice across objects."""

    stage: ClassVar[str] = "select"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "2"

    # Evidence thresholds.
    depth_tolerance: float = Field(
        default=0.01, gt=0.0, description="Rendered and measured depth within this agree (depth_inlier), metres."
    )
    depth_truncation: float = Field(
        default=0.03,
        gt=0.0,
        description="Depth errors are clipped at this in depth_error (a missed pixel counts this much), metres.",
    )
    free_space_margin: float = Field(
        default=0.01,
        ge=0.0,
        description="A point this far in front of the measured surface is in seen-empty space, metres.",
    )
    table_margin: float = Field(
        default=0.005, ge=0.0, description="Volume deeper than this below the table plane counts as below it, metres."
    )
    support_tolerance: float = Field(
        default=0.01, ge=0.0, description="A bottom this close to a support rests on it, metres."
    )
    support_gap_scale: float = Field(
        default=0.03, gt=0.0, description="Gap beyond the tolerance at which the floating term reaches 1, metres."
    )
    support_points: int = Field(
        default=200, ge=1, description="Points of a mesh's bottom used to measure its gap to other objects."
    )
    volume_samples: int = Field(
        default=3000,
        ge=100,
        description="Grid points in each mesh's bounding box for inside tests (volume, free space, penetration).",
    )
    occupancy_votes: int = Field(
        default=1, ge=1, description="Rays per inside test (majority); more tolerate meshes with small holes."
    )
    # Weights of the score (higher score is better).
    depth_inlier_weight: float = Field(
        default=1.0, ge=0.0, description="Reward per unit share of visible pixels whose depth the render explains."
    )
    depth_error_weight: float = Field(
        default=1.0, ge=0.0, description="Penalty per unit of the normalised robust depth error."
    )
    surface_free_space_weight: float = Field(
        default=2.0, ge=0.0, description="Penalty per unit share of rendered surface lying in seen-empty space."
    )
    volume_free_space_weight: float = Field(
        default=2.0, ge=0.0, description="Penalty per unit share of volume lying in seen-empty space."
    )
    silhouette_weight: float = Field(
        default=1.0, ge=0.0, description="Reward per unit of the visibility-aware silhouette IoU."
    )
    below_table_weight: float = Field(
        default=3.0, ge=0.0, description="Penalty per unit share of volume below the table."
    )
    penetration_weight: float = Field(
        default=3.0, ge=0.0, description="Penalty per unit of pairwise intersection over the smaller volume, per pair."
    )
    floating_weight: float = Field(default=1.0, ge=0.0, description="Penalty per unit of the floating term.")
    registration_weight: float = Field(
        default=0.0,
        ge=0.0,
        description="Reward per unit of the registration fitness (0: the depth terms already measure it).",
    )
    hypothesis_prior: tuple[float, ...] = Field(
        default=(2.0,),
        description="Reward added to hypothesis k (the generator's seed k), k < len; later seeds get 0. It is the "
        "generators' own ranking (seed 0 is their best guess, later seeds explore what was not seen), and the "
        "evidence terms only see the visible surface (see the module's known limit). Set (0.0,) to let the "
        "evidence alone decide.",
    )
    # Posterior and samples.
    temperature: float = Field(
        default=1.0, gt=0.0, description="Scores are read as log-posteriors at this temperature (weights, samples)."
    )
    samples: int = Field(
        default=1, ge=1, le=64, description="Complete scenes drawn from the scene score; the first is the selected one."
    )
    sample_sweeps: int = Field(default=2, ge=1, description="Gibbs sweeps over the objects between two drawn scenes.")
    sample_max_penetration: float = Field(
        default=0.05, ge=0.0, description="A sample never moves an object to a hypothesis penetrating others more."
    )
    sample_max_floating: float = Field(
        default=0.34, ge=0.0, description="A sample never moves an object to a hypothesis floating more (1: 4 cm)."
    )
    sample_fidelity: float = Field(
        default=0.1,
        ge=0.0,
        description="A sample gives an object only hypotheses whose depth error and free-space terms are at most "
        "this much (relative, plus 0.01) worse than its selected hypothesis's: every sample agrees with what was seen.",
    )
    sample_seed: int = Field(default=0, description="Seed of the sampler's random stream.")
    # Search.
    exhaustive_limit: int = Field(
        default=4096, ge=1, description="Try every combination when there are at most this many; otherwise ICM."
    )
    max_sweeps: int = Field(default=20, ge=1, description="ICM sweeps over the objects at most.")

    def build(self) -> ClassicalSelector:
        return ClassicalSelector(self)


UNARY_TERMS = (
    "depth_inlier",
    "depth_error",
    "surface_in_free_space",
    "volume_in_free_space",
    "silhouette_iou",
    "below_table",
)


@dataclass(eq=False)
class _Hypothesis:
    """One candidate's precomputed geometry and unary evidence."""

    candidate: Candidate
    raycaster: MeshRaycaster
    inside: np.ndarray  # (M, 3) camera-frame grid points inside the mesh
    cell_volume: float  # m^3 per grid point
    bounds: np.ndarray  # (2, 3) axis-aligned bounds, camera frame
    bottom: np.ndarray  # (B, 3) points of the mesh's lowest part (for support distances)
    table_gap: float  # lowest point's height above the table (inf without a table)
    terms: dict[str, float] = field(default_factory=dict)
    unary: float = 0.0

    @property
    def volume(self) -> float:
        return len(self.inside) * self.cell_volume


class ClassicalSelector:
    """The ``select`` stage's classical backend (see the module docstring)."""

    def __init__(self, config: ClassicalSelectConfig) -> None:
        self.config = config

    def select(self, context: SceneContext, candidates: Sequence[Candidate]) -> Selection:
        """Rank each object's hypotheses jointly across objects."""
        return select_scene(context, candidates, self.config)


def select_scene(context: SceneContext, candidates: Sequence[Candidate], config: ClassicalSelectConfig) -> Selection:
    """Score every candidate and choose one hypothesis per object jointly (module docstring)."""
    by_object = _group(candidates, len(context.masks))
    if not by_object:
        return Selection(ranking={}, scores={}, terms={})
    evidence = _Evidence.from_context(context, config)
    hypotheses = {i: [_prepare(c, evidence, config) for c in group] for i, group in by_object.items()}
    objects = sorted(hypotheses)
    pairs = _Pairs(hypotheses, evidence.has_table, config)
    scene = _SceneScore(hypotheses, pairs, config)

    counts = [len(hypotheses[i]) for i in objects]
    if int(np.prod(counts, dtype=np.float64)) <= config.exhaustive_limit:
        choice = max(
            (dict(zip(objects, combo, strict=True)) for combo in itertools.product(*(range(n) for n in counts))),
            key=scene.total,
        )
    else:
        choice = _iterated_conditional_modes(objects, hypotheses, scene, config)

    ranking: dict[int, list[int]] = {}
    scores: dict[tuple[int, int], float] = {}
    terms: dict[tuple[int, int], dict[str, float]] = {}
    for i in objects:
        local = []
        for h, hyp in enumerate(hypotheses[i]):
            parts = scene.conditional(i, h, choice)
            key = (i, hyp.candidate.hypothesis_index)
            scores[key] = parts["score"]
            terms[key] = {**hyp.terms, **parts}
            local.append((parts["score"], -h, hyp.candidate.hypothesis_index))
        local.sort(reverse=True)
        ranking[i] = [index for _, _, index in local]
    # The chosen hypothesis leads its ranking even if a float tie would order it otherwise.
    for i in objects:
        chosen = hypotheses[i][choice[i]].candidate.hypothesis_index
        ranking[i].remove(chosen)
        ranking[i].insert(0, chosen)
    weights = _posterior_weights(hypotheses, scores, config)
    for key, weight in weights.items():
        terms[key]["weight"] = weight
    samples = _samples(objects, hypotheses, scene, choice, config)
    return Selection(ranking=ranking, scores=scores, terms=terms, weights=weights, samples=samples)


def _posterior_weights(
    hypotheses: dict[int, list[_Hypothesis]], scores: dict[tuple[int, int], float], config: ClassicalSelectConfig
) -> dict[tuple[int, int], float]:
    """Each hypothesis's weight: the softmax of its object's reported scores (sums to 1 per object)."""
    weights = {}
    for i, group in hypotheses.items():
        keys = [(i, h.candidate.hypothesis_index) for h in group]
        for key, weight in zip(keys, softmax([scores[k] for k in keys], config.temperature), strict=True):
            weights[key] = float(weight)
    return weights


def _samples(
    objects: list[int],
    hypotheses: dict[int, list[_Hypothesis]],
    scene: _SceneScore,
    choice: dict[int, int],
    config: ClassicalSelectConfig,
) -> tuple[SceneSample, ...]:
    """The selected scene and, with ``samples`` > 1, scenes drawn from the scene score."""
    drawn = draw_scenes(
        objects,
        {i: len(hypotheses[i]) for i in objects},
        choice,
        scene.conditional,
        scene.total,
        samples=config.samples,
        temperature=config.temperature,
        sweeps=config.sample_sweeps,
        max_penetration=config.sample_max_penetration,
        max_floating=config.sample_max_floating,
        seed=config.sample_seed,
        faithful={
            i: faithful_set([h.terms for h in hypotheses[i]], choice[i], config.sample_fidelity) for i in objects
        },
    )
    return tuple(
        SceneSample({i: hypotheses[i][c[i]].candidate.hypothesis_index for i in objects}, score, weight)
        for c, score, weight in zip(drawn.choices, drawn.scores, drawn.weights, strict=True)
    )


def _group(candidates: Sequence[Candidate], object_count: int) -> dict[int, list[Candidate]]:
    groups: dict[int, list[Candidate]] = {}
    seen: set[tuple[int, int]] = set()
    for candidate in candidates:
        if not 0 <= candidate.object_index < object_count:
            raise SelectionError(
                f"candidate for object {candidate.object_index}, but the scene has {object_count} objects"
            )
        key = (candidate.object_index, candidate.hypothesis_index)
        if key in seen:
            raise SelectionError(f"hypothesis {key[1]} of object {key[0]} is given twice")
        seen.add(key)
        groups.setdefault(candidate.object_index, []).append(candidate)
    return groups


def _iterated_conditional_modes(
    objects: list[int], hypotheses: dict[int, list[_Hypothesis]], scene: _SceneScore, config: ClassicalSelectConfig
) -> dict[int, int]:
    choice = {i: int(np.argmax([h.unary for h in hypotheses[i]])) for i in objects}
    for _ in range(config.max_sweeps):
        changed = False
        for i in objects:
            best = max(range(len(hypotheses[i])), key=lambda h: (scene.total({**choice, i: h}), h == choice[i]))
            if best != choice[i]:
                choice[i] = best
                changed = True
        if not changed:
            break
    return choice


# ---------------------------------------------------------------------------- evidence


@dataclass(frozen=True, eq=False)
class _Evidence:
    """The observation in the forms the terms use.

    Attributes:
        depth: ``(H, W)`` measured depth, metres, 0 where invalid.
        valid: ``(H, W)`` bool measured pixels.
        seen_depth: ``(H, W)`` the nearest measured depth of each pixel's 3x3 neighbourhood
            (0 where the pixel has none): free-space tests use it, so a point just beside a
            silhouette is not called empty because the ray next to it reached the far table.
        masks: ``(K, H, W)`` visible masks.
        intrinsics: the camera.
        table_plane: ``(4,)`` or None.
    """

    depth: np.ndarray
    valid: np.ndarray
    seen_depth: np.ndarray
    masks: np.ndarray
    intrinsics: CameraIntrinsics
    table_plane: np.ndarray | None

    @property
    def has_table(self) -> bool:
        return self.table_plane is not None

    @classmethod
    def from_context(cls, context: SceneContext, config: ClassicalSelectConfig) -> _Evidence:
        frame = context.frame
        valid = frame.valid_depth
        depth = np.where(valid, frame.depth, 0.0).astype(np.float32)
        far = np.where(valid, depth, np.inf).astype(np.float32)
        nearest = cv2.erode(far, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        seen = np.where(valid & np.isfinite(nearest), nearest, 0.0).astype(np.float32)
        plane = None
        if context.table_plane is not None:
            plane = np.asarray(context.table_plane, dtype=np.float64)
            plane = plane / np.linalg.norm(plane[:3])
        return cls(depth, valid, seen, context.masks.astype(bool), frame.intrinsics, plane)

    def seen_past(self, points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """For ``(N, 3)`` camera-frame points: ``(N,)`` known-empty and ``(N,)`` known flags."""
        k = self.intrinsics
        z = points[:, 2]
        in_front = z > 1e-6
        safe = np.where(in_front, z, 1.0)
        u = np.floor(k.fx * points[:, 0] / safe + k.cx + 0.5).astype(np.int64)
        v = np.floor(k.fy * points[:, 1] / safe + k.cy + 0.5).astype(np.int64)
        inside = in_front & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        seen = np.zeros(len(points), np.float32)
        seen[inside] = self.seen_depth[v[inside], u[inside]]
        known = inside & (seen > 0)
        return known & (seen > z + margin), known


def _prepare(candidate: Candidate, evidence: _Evidence, config: ClassicalSelectConfig) -> _Hypothesis:
    """Build one hypothesis's geometry and unary terms."""
    mesh = candidate.mesh_in_camera
    raycaster = MeshRaycaster(mesh)
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    inside, cell_volume = _inside_grid(raycaster, bounds, config)
    surface = np.concatenate([np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles_center, np.float64)])
    if evidence.table_plane is not None:
        height = surface @ evidence.table_plane[:3] + evidence.table_plane[3]
        lowest = float(height.min())
        # The bottom: everything within a centimetre (or a fifth of the height) of the lowest point.
        reach = max(0.01, 0.2 * float(height.max() - lowest))
        bottom = surface[height <= lowest + reach]
        # A regular subset: the gap is a minimum over these, and distance queries are costly.
        bottom = bottom[:: max(1, int(np.ceil(len(bottom) / config.support_points)))]
        table_gap = lowest
    else:
        bottom, table_gap = surface, float("inf")
    hypothesis = _Hypothesis(candidate, raycaster, inside, cell_volume, bounds, bottom, table_gap)
    hypothesis.terms = _unary_terms(hypothesis, evidence, config)
    hypothesis.terms["prior"] = _prior(candidate.hypothesis_index, config)
    hypothesis.unary = _weighted_unary(hypothesis.terms, candidate.registration.fitness, config) + hypothesis.terms["prior"]
    hypothesis.terms["registration_fitness"] = float(candidate.registration.fitness)
    hypothesis.terms["volume"] = hypothesis.volume
    return hypothesis


def _inside_grid(
    raycaster: MeshRaycaster, bounds: np.ndarray, config: ClassicalSelectConfig
) -> tuple[np.ndarray, float]:
    """Regular grid points (cell centres) in the bounds that lie inside the mesh, and the cell volume."""
    extent = np.maximum(bounds[1] - bounds[0], 1e-6)
    spacing = float(np.cbrt(np.prod(extent) / config.volume_samples))
    counts = np.maximum(1, np.round(extent / spacing)).astype(int)
    cell = extent / counts
    axes = [bounds[0, d] + (np.arange(counts[d]) + 0.5) * cell[d] for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = grid[raycaster.occupancy(grid, votes=config.occupancy_votes)]
    return inside, float(np.prod(cell))


def _unary_terms(hypothesis: _Hypothesis, evidence: _Evidence, config: ClassicalSelectConfig) -> dict[str, float]:
    view = hypothesis.raycaster.render(evidence.intrinsics, np.eye(4))
    visible = evidence.masks[hypothesis.candidate.object_index]
    measured = visible & evidence.valid
    rendered = view.mask

    error = np.full(int(measured.sum()), config.depth_truncation)
    both = rendered[measured]
    error[both] = np.minimum(
        np.abs(view.depth[measured][both] - evidence.depth[measured][both]), config.depth_truncation
    )
    depth_inlier = float(np.mean(error < config.depth_tolerance)) if error.size else 0.0
    depth_error = float(np.mean(error) / config.depth_truncation) if error.size else 1.0

    seen = evidence.seen_depth
    known = rendered & (seen > 0)
    past = known & (seen > view.depth + config.free_space_margin)
    surface_in_free_space = float(past.sum() / max(1, known.sum()))

    outside_spill = past & ~visible
    union = (visible | outside_spill).sum()
    silhouette_iou = float((rendered & visible).sum() / union) if union else 0.0

    if len(hypothesis.inside):
        empty, _ = evidence.seen_past(hypothesis.inside, config.free_space_margin)
        volume_in_free_space = float(empty.mean())
    else:
        volume_in_free_space = 1.0  # no volume at all: not a closed shape, the worst case
    below_table = 0.0
    if evidence.table_plane is not None and len(hypothesis.inside):
        height = hypothesis.inside @ evidence.table_plane[:3] + evidence.table_plane[3]
        below_table = float(np.mean(height < -config.table_margin))
    return {
        "depth_inlier": depth_inlier,
        "depth_error": depth_error,
        "surface_in_free_space": surface_in_free_space,
        "volume_in_free_space": volume_in_free_space,
        "silhouette_iou": silhouette_iou,
        "below_table": below_table,
    }


def _prior(hypothesis_index: int, config: ClassicalSelectConfig) -> float:
    prior = config.hypothesis_prior
    return float(prior[hypothesis_index]) if 0 <= hypothesis_index < len(prior) else 0.0


def _weighted_unary(terms: dict[str, float], fitness: float, config: ClassicalSelectConfig) -> float:
    return float(
        config.depth_inlier_weight * terms["depth_inlier"]
        - config.depth_error_weight * terms["depth_error"]
        - config.surface_free_space_weight * terms["surface_in_free_space"]
        - config.volume_free_space_weight * terms["volume_in_free_space"]
        + config.silhouette_weight * terms["silhouette_iou"]
        - config.below_table_weight * terms["below_table"]
        + config.registration_weight * fitness
    )


# ---------------------------------------------------------------------------- pairs and the scene


class _Pairs:
    """Pairwise penetration and support gaps between hypotheses of different objects (lazy)."""

    def __init__(
        self, hypotheses: dict[int, list[_Hypothesis]], has_table: bool, config: ClassicalSelectConfig
    ) -> None:
        self.hypotheses = hypotheses
        self.has_table = has_table
        self.config = config
        self._penetration: dict[tuple[int, int, int, int], float] = {}
        self._gap: dict[tuple[int, int, int, int], float] = {}

    def penetration(self, i: int, h: int, j: int, g: int) -> float:
        """Intersection volume of two hypotheses over the smaller volume, in ``[0, 1]``."""
        key = (i, h, j, g) if i < j else (j, g, i, h)
        if key not in self._penetration:
            a, b = self.hypotheses[key[0]][key[1]], self.hypotheses[key[2]][key[3]]
            value = 0.0
            if _boxes_overlap(a.bounds, b.bounds, 0.0) and len(a.inside) and len(b.inside):
                a_in_b = b.raycaster.occupancy(a.inside, votes=self.config.occupancy_votes).sum() * a.cell_volume
                b_in_a = a.raycaster.occupancy(b.inside, votes=self.config.occupancy_votes).sum() * b.cell_volume
                value = float(min(1.0, 0.5 * (a_in_b + b_in_a) / min(a.volume, b.volume)))
            self._penetration[key] = value
        return self._penetration[key]

    def gap(self, i: int, h: int, j: int, g: int) -> float:
        """Distance from the bottom of hypothesis ``(i, h)`` to the surface of ``(j, g)``, metres."""
        key = (i, h, j, g)
        if key not in self._gap:
            a, b = self.hypotheses[i][h], self.hypotheses[j][g]
            reach = self.config.support_tolerance + self.config.support_gap_scale
            value = float("inf")
            if len(a.bottom) and _boxes_overlap(a.bounds, b.bounds, reach):
                value = float(b.raycaster.distance(a.bottom).min())
            self._gap[key] = value
        return self._gap[key]


def _boxes_overlap(a: np.ndarray, b: np.ndarray, slack: float) -> bool:
    return bool(np.all(a[0] <= b[1] + slack) and np.all(b[0] <= a[1] + slack))


class _SceneScore:
    """The scene score of a choice (one hypothesis per object) and its per-object parts."""

    def __init__(self, hypotheses: dict[int, list[_Hypothesis]], pairs: _Pairs, config: ClassicalSelectConfig) -> None:
        self.hypotheses = hypotheses
        self.pairs = pairs
        self.config = config
        self.objects = sorted(hypotheses)

    def floating(self, i: int, choice: dict[int, int], *, without: int | None = None) -> float:
        """Floating term of object ``i`` under ``choice`` (ignoring object ``without``)."""
        if not self.pairs.has_table:
            return 0.0
        h = choice[i]
        gap = max(0.0, self.hypotheses[i][h].table_gap)
        if gap <= self.config.support_tolerance:
            return 0.0  # on the table: no need to look for other supports
        for j in self.objects:
            if j != i and j != without:
                gap = min(gap, self.pairs.gap(i, h, j, choice[j]))
        excess = gap - self.config.support_tolerance
        return float(np.clip(excess / self.config.support_gap_scale, 0.0, 1.0))

    def total(self, choice: dict[int, int]) -> float:
        c = self.config
        value = sum(self.hypotheses[i][choice[i]].unary for i in self.objects)
        for a, b in itertools.combinations(self.objects, 2):
            value -= c.penetration_weight * self.pairs.penetration(a, choice[a], b, choice[b])
        value -= c.floating_weight * sum(self.floating(i, choice) for i in self.objects)
        return float(value)

    def conditional(self, i: int, h: int, choice: dict[int, int]) -> dict[str, float]:
        """Object ``i``'s hypothesis ``h`` with the others at ``choice``: its score and parts."""
        c = self.config
        trial = {**choice, i: h}
        penetration = sum(self.pairs.penetration(i, h, j, trial[j]) for j in self.objects if j != i)
        floating = self.floating(i, trial)
        # How much less the others float because this hypothesis is there to rest on.
        supports = sum(self.floating(j, trial, without=i) - self.floating(j, trial) for j in self.objects if j != i)
        unary = self.hypotheses[i][h].unary
        score = unary - c.penetration_weight * penetration - c.floating_weight * (floating - supports)
        return {
            "unary": unary,
            "penetration": float(penetration),
            "floating": floating,
            "supports_others": float(supports),
            "score": float(score),
        }
