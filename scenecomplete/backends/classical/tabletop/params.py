"""The tabletop analysis's parameters, and the depth noise model they scale with.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class TabletopParams(BaseModel):
    """Parameters of the tabletop analysis (plane, edges, merging); all enter artifact keys."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(default=0, description="Seed of the RANSAC plane sampler.")
    plane_threshold: float = Field(
        default=0.008, gt=0, description="RANSAC inlier distance to the table plane, metres."
    )
    ransac_iterations: int = Field(default=300, ge=1, description="Number of RANSAC plane hypotheses.")
    ransac_sample: int = Field(default=4000, ge=3, description="Points subsampled to score RANSAC hypotheses.")
    below_penalty: float = Field(
        default=0.5, ge=0, description="RANSAC score penalty per point behind a plane (prefers the support surface)."
    )
    min_plane_fraction: float = Field(
        default=0.15, ge=0, le=1, description="Fraction of valid depth pixels the table must cover to count as found."
    )
    plane_normal_tolerance_deg: float = Field(
        default=15.0,
        gt=0,
        lt=90,
        description="Table inliers' normals must mostly lie within this angle of the plane's, degrees.",
    )
    table_colour_sigma: float = Field(
        default=5.0,
        gt=0,
        description="Colour distance from the table (in its standard deviations) that marks a flat object.",
    )
    depth_noise: float = Field(
        default=0.0015,
        ge=0,
        description="Depth noise (one sigma) at 1 m, metres; it grows with depth squared (stereo and ToF sensors).",
    )
    support_candidates: int = Field(
        default=4, ge=1, description="Planes searched for the support surface, largest first."
    )
    min_support_fraction: float = Field(
        default=0.04, ge=0, le=1, description="Fraction of valid depth pixels a smaller support candidate must hold."
    )
    min_support_area: float = Field(
        default=0.08, ge=0, description="Area a support surface above the largest plane must cover, square metres."
    )
    min_support_rise: float = Field(
        default=0.25,
        ge=0,
        description="Height a support surface must stand above the largest plane (a table over the floor), metres.",
    )
    workspace_box: tuple[float, float, float, float, float, float] | None = Field(
        default=None,
        description="Camera-frame box (x0, x1, y0, y1, z0, z1), metres, outside which depth is background.",
    )
    analysis_max_size: int = Field(
        default=640, ge=64, description="Larger frames are analysed subsampled to this many pixels on their long side."
    )
    surface_colour_sigma: float = Field(
        default=3.0,
        gt=0,
        description="Colour distance from the table (in its standard deviations) within which a pixel extends its surface.",
    )
    min_height: float = Field(default=0.006, ge=0, description="Height above the table where objects start, metres.")
    max_height: float = Field(default=0.5, gt=0, description="Height above the table where objects end, metres.")
    depth_edge_abs: float = Field(
        default=0.01, gt=0, description="Smallest depth jump across 2 pixels that is an edge, metres."
    )
    depth_edge_rel: float = Field(
        default=0.02, ge=0, description="Depth jump across 2 pixels that is an edge, as a fraction of depth."
    )
    normal_radius: int = Field(
        default=3, ge=1, description="Half-size of the window smoothing points for normals, pixels."
    )
    concave_angle_deg: float = Field(
        default=25.0, gt=0, lt=180, description="Normal angle across a concave crease that is an edge, degrees."
    )
    colour_edge: float = Field(
        default=14.0, gt=0, description="Lab difference across 2 pixels (1.5x across 4) that is a colour edge."
    )
    colour_merge: float = Field(
        default=10.0, gt=0, description="Shading-invariant colour distance below which adjacent regions merge."
    )
    convex_merge_solidity: float = Field(
        default=0.7,
        gt=0,
        description="Union solidity (area over convex hull) at which regions of any colour merge across a smooth boundary.",
    )
    flat_contrast: float = Field(
        default=5.0,
        ge=0,
        description="Colour distance from the table around it above which a flat region off the table's colour model is an object.",
    )
    convex_merge_shared: float = Field(
        default=0.1,
        ge=0,
        le=1,
        description="Fraction of the smaller region's outline two regions must share to merge as one convex silhouette.",
    )
    seen_into_colour_merge: float = Field(
        default=20.0, gt=0, description="Colour distance below which a region seen behind another may be its inside."
    )
    seen_into_concavity: float = Field(
        default=0.1, ge=0, le=1, description="Share of concave pixels a region seen behind another needs to be its inside."
    )
    seen_into_solidity: float = Field(
        default=0.8, gt=0, description="Union solidity at which a region seen behind another is its inside (a bowl's)."
    )
    part_fraction: float = Field(
        default=0.15,
        gt=0,
        le=1,
        description="A region this much smaller than its neighbour, joined by a crease, may be its part (a cap).",
    )
    part_shared: float = Field(
        default=0.1,
        ge=0,
        le=1,
        description="Fraction of its outline a part or a fragment of a similar colour must share with the "
        "region it joins (a cap sits on its bottle; an object that only touches another at its tip is not its part).",
    )
    solidity_tolerance: float = Field(
        default=0.02, ge=0, description="How much less convex than its parts a colour-blind merge may be."
    )
    crease_colour_merge: float = Field(
        default=4.0,
        ge=0,
        description="Colour distance below which regions merge across a concave crease (not a depth jump).",
    )
    geometric_boundary: float = Field(
        default=0.4, gt=0, le=1, description="Fraction of depth-jump or concave pixels that makes a boundary a cut."
    )
    jump_boundary: float = Field(
        default=0.5, gt=0, le=1, description="Fraction of depth-jump pixels that keeps even small fragments apart."
    )
    fragment_fraction: float = Field(
        default=0.0015, ge=0, description="Regions smaller than this fraction of the image join a neighbour."
    )
    min_object_fraction: float = Field(
        default=0.0006, ge=0, description="Objects smaller than this fraction of the image are dropped."
    )
    min_object_height: float = Field(
        default=0.012, ge=0, description="Objects must reach this height above the table, metres."
    )
    min_over_table: float = Field(
        default=0.5, ge=0, le=1, description="Fraction of an object that must lie over the table's extent."
    )
    bridge_gap_fraction: float = Field(
        default=0.08,
        ge=0,
        description="Widest occluder that may split one object in two, as a fraction of the image size.",
    )
    fill_radius: int = Field(default=8, ge=0, description="How far masks may grow into pixels without depth, pixels.")
    halo_px: int = Field(
        default=12,
        ge=0,
        description="Width of the band beside the table's surface where table-coloured pixels that read above "
        "it are the table seen through the sensor's smoothed depth edge, pixels at the analysis resolution.",
    )
    halo_height: float = Field(
        default=0.05, ge=0, description="Highest a table-coloured pixel of that band may read, metres."
    )
    halo_evidence: float = Field(
        default=0.25,
        ge=0,
        le=1,
        description="How much larger the share of pixels reading above the table must be just outside clearly "
        "coloured objects than a little further out, for the frame's depth outlines to count as fattened, so "
        "that the halo band applies at all.",
    )

    @model_validator(mode="after")
    def _heights_ordered(self) -> TabletopParams:
        if self.min_height >= self.max_height:
            raise ValueError(f"min_height ({self.min_height}) must be below max_height ({self.max_height})")
        box = self.workspace_box
        if box is not None and not (box[0] < box[1] and box[2] < box[3] and box[4] < box[5]):
            raise ValueError(f"workspace_box must be (x0, x1, y0, y1, z0, z1) with each low below its high, got {box}")
        return self


def noise_sigma(depth: np.ndarray | float, params: TabletopParams) -> np.ndarray | float:
    """Depth noise (one sigma, metres) at ``depth`` metres: ``depth_noise * z^2``."""
    return params.depth_noise * np.square(depth)
