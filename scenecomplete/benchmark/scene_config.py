"""What a generated benchmark scene is made of: :class:`SceneConfig` and its named choices."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from scenecomplete.benchmark.noise import DepthNoiseParams

TABLE_ID = -1
"""``supported_by`` value meaning the table."""

APPEARANCES = ("flat", "printed")
"""Values of :attr:`SceneConfig.appearance`."""
CAMERAS = ("oblique", "varied")
"""Values of :attr:`SceneConfig.camera`."""
VIEWS = ("oblique", "top_down", "table_edge")
"""Kinds of view a ``"varied"`` camera draws from (:attr:`GeneratedScene.camera_view`)."""


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are generated; lengths in metres, angles in degrees."""

    n_objects_range: tuple[int, int] = (3, 8)
    """Inclusive range of the object count when :func:`generate_scene` is not given one."""
    model_names: tuple[str, ...] | None = None
    """Model pool; None: every YCB model no larger than ``max_model_extent_m``."""
    max_model_extent_m: float = 0.28
    """Models whose bounding box is longer than this are left out of the default pool
    (033_spatula, 048_hammer, 059_chain, 073-g_lego_duplo)."""
    table_size_m: tuple[float, float] = (2.0, 1.4)
    """Table top extent along world x and y, centred on the clutter."""
    table_thickness_m: float = 0.03
    clutter_radius_m: float = 0.16
    """Objects' centres of mass stay within this distance of the clutter centre."""
    max_stack_height_m: float = 0.35
    """No part of an object may be higher than this above the table."""
    max_stack_levels: int = 2
    """Objects on the table are level 1; an object may rest on objects of level 1 only (so
    level 2 at most): no towers that bury what is under them."""
    on_top_probability: float = 0.2
    """Chance that a candidate is dropped onto the top of a placed object."""
    overlap_probability: float = 0.35
    """Chance that a candidate's XY hull overlaps a placed object's (it lands on its edge and leans)."""
    touch_gap_range: tuple[float, float] = (1.0, 1.08)
    """Otherwise, centre distance over the just-touching distance of the two XY hulls."""
    overlap_range: tuple[float, float] = (0.55, 0.95)
    """Centre distance over the just-touching distance for overlapping candidates."""
    contact_tolerance_m: float = 0.001
    """Gaps up to this count as contacts in the support polygon."""
    penetration_tolerance_m: float = 0.001
    """Largest accepted interpenetration depth."""
    stability_margin_m: float = 0.0015
    """The centre of mass may lie this far outside the support polygon (mesh resolution)."""
    max_tilt_deg: float = 60.0
    """Largest rotation away from the stable resting pose while settling."""
    tilt_step_deg: float = 4.0
    """First tipping step while settling (halved whenever the object rocks back)."""
    max_settle_steps: int = 30
    max_attempts_per_object: int = 10
    """Candidates tried for one model before another model is drawn instead."""

    camera_elevation_deg: tuple[float, float] = (30.0, 80.0)
    camera_distance_m: tuple[float, float] = (0.4, 0.9)
    camera_roll_deg: tuple[float, float] = (-5.0, 5.0)
    camera_candidates: int = 6
    """Azimuths tried; the one with the most occlusion (every object >= min_visible_fraction) wins."""
    min_visible_fraction: float = 0.15
    layout_attempts: int = 3
    """Layouts tried (with derived seeds) until one has a view where every object is at least
    ``min_visible_fraction`` visible; the last is kept if none does."""
    view_margin: float = 1.08
    """The clutter's bounding sphere, enlarged by this factor, must fit in the field of view."""
    camera: Literal["oblique", "varied"] = "oblique"
    """"oblique": every view from ``camera_elevation_deg`` over a table filling the view;
    "varied": each scene draws one of :data:`VIEWS` (``view_weights``) and a floor is rendered."""
    view_weights: tuple[float, float, float] = (0.4, 0.3, 0.3)
    """Chances of the oblique, top-down and table-edge views under ``camera="varied"``."""
    top_down_elevation_deg: tuple[float, float] = (70.0, 90.0)
    """Elevation range of top-down views."""
    table_edge_elevation_deg: tuple[float, float] = (25.0, 45.0)
    """Elevation range of table-edge views: low enough to look past the edge onto the floor."""
    table_edge_margin_m: tuple[float, float] = (0.04, 0.15)
    """How far the table's edge lies beyond the clutter's far end in table-edge views."""
    table_edge_azimuth_deg: float = 30.0
    """Table-edge views try azimuths up to this far either side of facing the edge head-on."""
    floor_drop_m: float = 0.7
    """Height of the table top above the floor (rendered under ``camera="varied"`` only)."""

    appearance: Literal["flat", "printed"] = "flat"
    """"flat": one named colour per object; "printed": that colour overprinted with seeded
    labels, stripes, text and cap colours (:mod:`~scenecomplete.benchmark.appearance`)."""

    rgb_noise_sigma: float = 2.0
    """Standard deviation of additive colour noise, 8-bit levels."""
    noise: DepthNoiseParams = field(default_factory=DepthNoiseParams)
    """Depth sensor model."""
