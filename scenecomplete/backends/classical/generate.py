"""Classical generator: geometric shape completion, metric and in the camera frame.

Every family proposes an occupancy in a voxel grid standing on the table; the shared finishing
step carves it by what the camera saw empty, keeps it above the table (or the object it is
stacked on), keeps the observed surface inside it, and closes it with marching cubes (see
:mod:`scenecomplete.backends.classical.shapes`).

Seed 0 is the best guess: the first family (``auto``: a wall-thickness shell for what looks
thin-walled — a vessel seen into, a plate, a lid, a rim the camera sees through — and the best
superquadric for everything else) with the default growth and thickness prior. Every later seed
draws the hidden geometry from explicit priors (:mod:`.priors`): the family (extrusion, the
other side of ``auto``'s decision, mirror symmetry, revolution, the visual hull, ...), which of
its alternatives (orientation, symmetry plane, wall thickness), how far the hidden side grows
and extends along the viewing ray, and how deep thin parts reach. The finishing step carves
every draw by the same observation, so the seeds agree on what was seen and differ where
nothing was.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, ClassVar

import cv2
import numpy as np
from pydantic import Field, field_validator, model_validator

from scenecomplete.backends.classical.priors import HiddenPrior, draw_prior
from scenecomplete.backends.classical.shapes.extrusion import extrusion_occupancy
from scenecomplete.backends.classical.shapes.freespace import free_space_from_depth
from scenecomplete.backends.classical.shapes.revolution import revolution_occupancy
from scenecomplete.backends.classical.shapes.shell import (
    is_thin_walled,
    see_through_fraction,
    seen_into_fraction,
    shell_occupancy,
)
from scenecomplete.backends.classical.shapes.superquadric import superquadric_occupancy
from scenecomplete.backends.classical.shapes.symmetry import symmetry_occupancy
from scenecomplete.backends.classical.shapes.thickness import ray_reach
from scenecomplete.backends.classical.shapes.visualhull import visual_hull_occupancy
from scenecomplete.backends.classical.shapes.volume import (
    Observation,
    finish_occupancy,
    observe,
    occupancy_to_mesh,
)
from scenecomplete.geometry.camera import backproject
from scenecomplete.model import Pose
from scenecomplete.stages.contracts import GeneratedShape, GenerationInput
from scenecomplete.stages.registry import BackendConfig

Proposal = Callable[[Observation, int], np.ndarray]
"""A family: ``(observation, round) -> (nx, ny, nz) bool`` occupancy proposal."""

_BACK_EXTENSIONS = (0.0, 0.3, 0.6)
_RADIUS_SCALES = (1.0, 1.1, 0.9)
_THICKNESSES = (1.0, 0.7, 1.4)
_WALLS = (0.003, 0.005, 0.002)
_MAX_OTHER_POINTS = 30000
"""The other objects' points that find what an object is stacked on (a fixed subset)."""


def _auto(observation: Observation, round_: int) -> np.ndarray:
    # The default: a vessel, plate or lid gets a shell, everything else a superquadric.
    if is_thin_walled(observation):
        return shell_occupancy(observation, thickness=_WALLS[round_ % 3])
    return superquadric_occupancy(observation, rank=round_)


def _runner_up(observation: Observation, round_: int) -> np.ndarray:
    # What "auto" would propose had its choice gone the other way: a solid superquadric for a
    # thin-walled-looking object, else the next-best superquadric orientation.
    if is_thin_walled(observation):
        return superquadric_occupancy(observation, rank=round_)
    return superquadric_occupancy(observation, rank=round_ + 1)


FAMILIES: dict[str, Proposal] = {
    "auto": _auto,
    "runner_up": _runner_up,
    "superquadric": lambda obs, r: superquadric_occupancy(obs, rank=r),
    "revolution": lambda obs, r: revolution_occupancy(obs, radius_scale=_RADIUS_SCALES[r % 3]),
    "symmetry": lambda obs, r: symmetry_occupancy(obs, rank=r),
    "extrusion": lambda obs, r: extrusion_occupancy(obs, back_extension=_BACK_EXTENSIONS[r % 3], stacked=r % 2 == 0),
    "visual_hull": lambda obs, r: visual_hull_occupancy(obs, thickness=_THICKNESSES[r % 3]),
    "shell": lambda obs, r: shell_occupancy(obs, thickness=_WALLS[r % 3]),
}
"""The candidate families by name (see each module for its design)."""


class ClassicalGenerateConfig(BackendConfig):
    """Geometric shape completion from the partial cloud, the table and the camera's free space."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "5"

    families: tuple[str, ...] = Field(
        default=("auto", "extrusion", "runner_up", "symmetry", "revolution", "visual_hull"),
        description="Families the seeds draw from: seed 0 uses the first, later seeds draw one by family_weights.",
    )
    family_weights: tuple[float, ...] | None = Field(
        default=None,
        description="Prior weight of each of families for seeds after 0 (None: priors.FAMILY_WEIGHTS by name).",
    )
    free_margin: float = Field(
        default=0.003, gt=0, description="Metres a point must lie in front of the seen depth to be empty."
    )
    cells_across: int = Field(
        default=30, ge=8, le=128, description="Voxels across the object's largest observed dimension."
    )
    thin_walled_cells_across: int = Field(
        default=45,
        ge=8,
        le=128,
        description="Voxels across an object that looks thin-walled: a shell is two or three voxels thick, and the "
        "default grid's voxels (5 mm for a bowl) make it several times thicker than a wall of a few millimetres.",
    )
    min_voxel: float = Field(default=0.0025, gt=0, description="Smallest voxel edge, metres.")
    max_voxel: float = Field(default=0.008, gt=0, description="Largest voxel edge, metres.")
    back_extent: float = Field(default=0.8, gt=0, description="How deep the hidden back may be, in object sizes.")
    max_voxels: int = Field(
        default=4_000_000, ge=1000,
        description="Most voxels an object's grid may have (about 100 bytes each); a larger object fails, named.",
    )
    max_faces: int = Field(default=5000, ge=100, description="Meshes with more faces are decimated (kept closed).")
    table_margin: float | None = Field(
        default=None,
        ge=0,
        description="Metres above the table from which a ray that saw the table is empty (None: the table is "
        "carved like any surface, with free_margin).",
    )
    neighbour_skin: float = Field(
        default=0.01,
        ge=0,
        description="Metres behind another object's seen surface that are its body, not this object's (0: off).",
    )
    grow: int = Field(
        default=1,
        ge=0,
        le=3,
        description="Voxels the hidden side of every proposal is grown by: a hidden back that reaches a little too "
        "far is safer for a grasp planner than one that stops short (dev scenes: GC 56% -> 38% for -0.006 MIoU).",
    )
    grow_back: int = Field(
        default=0, ge=0, le=6, description="Voxels every proposal is extended by along the camera's viewing ray."
    )
    inflate: float = Field(default=0.0, ge=0, le=0.01, description="Metres every mesh is offset outwards by.")
    snap: bool = Field(default=True, description="Move the seen surface of each mesh onto the observed points.")
    reach_factor: float | None = Field(
        default=1.5,
        gt=0,
        description="An object reaches behind its seen surface at most this many local image thicknesses "
        "(None: no limit).",
    )

    @field_validator("families")
    @classmethod
    def _known_families(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [name for name in value if name not in FAMILIES]
        if unknown or not value:
            raise ValueError(f"unknown families {unknown} (known: {', '.join(FAMILIES)})")
        return value

    @model_validator(mode="after")
    def _weights_per_family(self) -> ClassicalGenerateConfig:
        weights = self.family_weights
        if weights is not None and (len(weights) != len(self.families) or min(weights) < 0 or sum(weights) <= 0):
            raise ValueError(f"family_weights needs one non-negative weight per family ({len(self.families)}), "
                             f"not all 0; got {weights}")
        return self

    def key_params(self) -> dict[str, Any]:
        # The voxel cap refuses an object or lets it through unchanged: it is in no key.
        params = super().key_params()
        params.pop("max_voxels", None)
        return params

    def build(self) -> ClassicalGenerator:
        return ClassicalGenerator(self)


_OBSERVATIONS_KEPT = 8
"""Objects whose observation is kept for their other seeds (only the amodal cone differs)."""


class ClassicalGenerator:
    """The :class:`~scenecomplete.stages.contracts.Generator` of the classical profile.

    The seeds of one object share everything but the amodal silhouette, so the object's
    observation (free space, grid, floor) and the fits that depend only on it are computed
    once and kept for the object's other seeds (a small cache keyed by the inputs' content).
    """

    def __init__(self, config: ClassicalGenerateConfig) -> None:
        self.config = config
        self._observations: OrderedDict[str, Observation] = OrderedDict()
        self._lock = threading.Lock()

    def prior_for_seed(self, seed: int) -> HiddenPrior:
        """The hidden-geometry assumptions of a seed's hypothesis (:func:`.priors.draw_prior`)."""
        c = self.config
        return draw_prior(seed, c.families, grow=c.grow, grow_back=c.grow_back, weights=c.family_weights)

    def observe(self, request: GenerationInput) -> Observation:
        """The object's voxel observation (grid, cleaned points, free space, amodal cone)."""
        key = _observation_key(request)
        with self._lock:
            known = self._observations.get(key)
            if known is not None:
                self._observations.move_to_end(key)
        if known is not None:
            return known.with_amodal(request.amodal.mask)
        observation = self._observe(request)
        with self._lock:
            self._observations[key] = observation
            while len(self._observations) > _OBSERVATIONS_KEPT:
                self._observations.popitem(last=False)
        return observation

    def _observe(self, request: GenerationInput) -> Observation:
        evidence = self._frame_evidence(request)

        def at(cells_across: int) -> Observation:
            return observe(
                request.points,
                request.context.table_plane,
                amodal_mask=request.amodal.mask,
                cells_across=cells_across,
                voxel_range=(self.config.min_voxel, self.config.max_voxel),
                back_extent=self.config.back_extent,
                max_voxels=self.config.max_voxels,
                name=f"scene {request.context.frame.scene_id}, object {request.object_index}",
                **evidence,
            )

        coarse = at(self.config.cells_across)
        finer = self.config.thin_walled_cells_across > self.config.cells_across
        if not finer or coarse.grid.voxel <= self.config.min_voxel or not is_thin_walled(coarse):
            return coarse
        fine = at(self.config.thin_walled_cells_across)
        # The decision stands as taken on the coarse grid (the height-map tests are grid-based,
        # and the finer grid must not turn the object back into a solid).
        fine.memo.update(coarse.memo)
        return fine

    def _frame_evidence(self, request: GenerationInput) -> dict:
        """What the frame says about the object, whatever its voxel grid: :func:`observe`'s
        free space, neighbours, thickness prior and silhouette tests."""
        frame = request.context.frame
        masks = np.asarray(request.context.masks, dtype=bool)
        free_space = free_space_from_depth(
            frame.depth,
            frame.intrinsics,
            masks,
            margin=self.config.free_margin,
            table_plane=request.context.table_plane if self.config.table_margin is not None else None,
            table_margin=self.config.table_margin or 0.0,
        )
        others = np.asarray(np.delete(masks, request.object_index, axis=0).any(axis=0)) if len(masks) > 1 else None
        other_points, other_labels = None, None
        if others is not None:
            per_object = [
                backproject(frame.depth, frame.intrinsics, mask)
                for j, mask in enumerate(masks)
                if j != request.object_index
            ]
            other_points = np.concatenate(per_object)
            other_labels = np.concatenate([np.full(len(p), j) for j, p in enumerate(per_object)])
            if len(other_points) > _MAX_OTHER_POINTS:
                pick = np.random.default_rng(0).choice(len(other_points), _MAX_OTHER_POINTS, replace=False)
                other_points, other_labels = other_points[pick], other_labels[pick]
        return {
            "free_space": free_space,
            "other_points": other_points,
            "other_labels": other_labels,
            "ray_reach": None
            if self.config.reach_factor is None
            else ray_reach(frame.depth, frame.intrinsics, masks, request.object_index, factor=self.config.reach_factor),
            "neighbour_skin": self._neighbour_skin(frame.depth, others),
            "see_through": see_through_fraction(frame.depth, masks[request.object_index]),
            "seen_into": seen_into_fraction(frame.depth, frame.intrinsics, masks[request.object_index]),
        }

    def _neighbour_skin(self, depth: np.ndarray, others: np.ndarray | None) -> np.ndarray | None:
        if others is None or self.config.neighbour_skin <= 0:
            return None
        # Two pixels in from the neighbours' mask edges: a mask edge can hold this object's rim.
        inner = cv2.erode(others.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        valid = np.isfinite(depth) & (depth > 0)
        return np.where(inner & valid, self.config.neighbour_skin, 0.0).astype(np.float32)

    def occupancy(self, observation: Observation, seed: int) -> np.ndarray:
        """``(nx, ny, nz)`` bool finished occupancy of the seed's hypothesis."""
        prior = self.prior_for_seed(seed)
        return finish_occupancy(
            FAMILIES[prior.family](observation, prior.round),
            observation,
            grow=prior.grow,
            grow_back=prior.grow_back,
            reach_scale=prior.reach_scale,
        )

    def generate(self, request: GenerationInput, seed: int) -> GeneratedShape:
        """A closed metric mesh of the whole object in the camera frame."""
        observation = self.observe(request)
        mesh = occupancy_to_mesh(
            self.occupancy(observation, seed), observation, max_faces=self.config.max_faces, snap=self.config.snap,
            inflate=self.config.inflate
        )
        return GeneratedShape(
            mesh=mesh,
            view_pose=Pose.identity(),
            view_intrinsics=request.context.frame.intrinsics,
            metric=True,
        )


def _observation_key(request: GenerationInput) -> str:
    """Content digest of everything an observation depends on except the amodal mask."""
    digest = hashlib.blake2b(digest_size=16)
    frame = request.context.frame
    for array in (frame.depth, request.context.masks, request.points):
        array = np.ascontiguousarray(array)
        digest.update(str((array.dtype, array.shape)).encode())
        digest.update(array.data)
    plane = request.context.table_plane
    digest.update(b"none" if plane is None else np.asarray(plane, dtype=np.float64).tobytes())
    digest.update(f"{request.object_index}|{frame.intrinsics.model_dump_json()}".encode())
    return digest.hexdigest()
