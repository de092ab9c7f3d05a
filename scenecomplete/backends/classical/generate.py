"""Classical generator: geometric shape completion, metric and in the camera frame.

Each seed picks a candidate family (``families[seed % len(families)]``) and, on later rounds
through the list (``seed // len(families)``), a different initialisation or prior of that
family, so the seeds of one object are genuinely different hypotheses for the select stage.
Every family proposes an occupancy in a voxel grid standing on the table; the shared finishing
step carves it by what the camera saw empty, keeps it above the table (or the object it is
stacked on), keeps the observed surface inside it, and closes it with marching cubes (see
:mod:`scenecomplete.backends.classical.shapes`).

The default order puts the best family first (seed 0, ``auto``: a wall-thickness shell for
what looks thin-walled — a vessel seen into, a plate, a lid — and the best superquadric for
everything else), then the most different plausible alternatives: the carved footprint
extrusion (seed 1), ``auto``'s runner-up (seed 2: the other side of its decision, or the next
superquadric orientation), mirror symmetry, revolution and the visual hull.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import numpy as np
from pydantic import Field, field_validator

from scenecomplete.backends.classical.shapes.extrusion import extrusion_occupancy
from scenecomplete.backends.classical.shapes.freespace import free_space_from_depth
from scenecomplete.backends.classical.shapes.revolution import revolution_occupancy
from scenecomplete.backends.classical.shapes.shell import is_thin_walled, shell_occupancy
from scenecomplete.backends.classical.shapes.superquadric import superquadric_occupancy
from scenecomplete.backends.classical.shapes.symmetry import symmetry_occupancy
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
_WALLS = (0.005, 0.008, 0.0035)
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
    version: ClassVar[str] = "1"

    families: tuple[str, ...] = Field(
        default=("auto", "extrusion", "runner_up", "symmetry", "revolution", "visual_hull"),
        description="Families by seed: seed s uses families[s % len]; the first is the default (seed 0).",
    )
    free_margin: float = Field(
        default=0.005, gt=0, description="Metres a point must lie in front of the seen depth to be empty."
    )
    cells_across: int = Field(
        default=36, ge=8, le=128, description="Voxels across the object's largest observed dimension."
    )
    min_voxel: float = Field(default=0.0025, gt=0, description="Smallest voxel edge, metres.")
    max_voxel: float = Field(default=0.008, gt=0, description="Largest voxel edge, metres.")
    back_extent: float = Field(default=0.8, gt=0, description="How deep the hidden back may be, in object sizes.")
    max_faces: int = Field(default=5000, ge=100, description="Meshes with more faces are decimated (kept closed).")

    @field_validator("families")
    @classmethod
    def _known_families(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [name for name in value if name not in FAMILIES]
        if unknown or not value:
            raise ValueError(f"unknown families {unknown} (known: {', '.join(FAMILIES)})")
        return value

    def build(self) -> ClassicalGenerator:
        return ClassicalGenerator(self)


class ClassicalGenerator:
    """The :class:`~scenecomplete.stages.contracts.Generator` of the classical profile."""

    def __init__(self, config: ClassicalGenerateConfig) -> None:
        self.config = config

    def family_for_seed(self, seed: int) -> tuple[str, int]:
        """The family name and round a seed selects."""
        families = self.config.families
        return families[seed % len(families)], seed // len(families)

    def observe(self, request: GenerationInput) -> Observation:
        """The object's voxel observation (grid, cleaned points, free space, amodal cone)."""
        frame = request.context.frame
        masks = np.asarray(request.context.masks, dtype=bool)
        free_space = free_space_from_depth(frame.depth, frame.intrinsics, masks, margin=self.config.free_margin)
        others = np.delete(masks, request.object_index, axis=0).any(axis=0) if len(masks) > 1 else None
        other_points = backproject(frame.depth, frame.intrinsics, others) if others is not None else None
        if other_points is not None and len(other_points) > _MAX_OTHER_POINTS:
            pick = np.random.default_rng(0).choice(len(other_points), _MAX_OTHER_POINTS, replace=False)
            other_points = other_points[pick]
        return observe(
            request.points,
            request.context.table_plane,
            free_space,
            request.amodal.mask,
            cells_across=self.config.cells_across,
            voxel_range=(self.config.min_voxel, self.config.max_voxel),
            back_extent=self.config.back_extent,
            other_points=other_points,
        )

    def occupancy(self, observation: Observation, seed: int) -> np.ndarray:
        """``(nx, ny, nz)`` bool finished occupancy of the seed's hypothesis."""
        family, round_ = self.family_for_seed(seed)
        return finish_occupancy(FAMILIES[family](observation, round_), observation)

    def generate(self, request: GenerationInput, seed: int) -> GeneratedShape:
        """A closed metric mesh of the whole object in the camera frame."""
        observation = self.observe(request)
        mesh = occupancy_to_mesh(self.occupancy(observation, seed), observation, max_faces=self.config.max_faces)
        return GeneratedShape(
            mesh=mesh,
            view_pose=Pose.identity(),
            view_intrinsics=request.context.frame.intrinsics,
            metric=True,
        )
