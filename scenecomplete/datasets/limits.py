"""What a frame may be before anything is allocated for it: caps on files and images, and
plausibility checks on the camera and the depth units.

The caps bound memory: an image is refused from its header, before it is decoded, and a file
from its size, before it is read. The plausibility checks catch frames that decode fine but
cannot be a tabletop seen by a pinhole camera (a focal length of 0.001 px, depth stored in
metres as 16-bit 0/1). Each plausibility check has an override, for the user who knows better.
None of these settings changes a result: a frame is either refused or read exactly as before,
so they are not part of any artifact key.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from scenecomplete.errors import InputError, LimitExceeded


class FrameLimits(BaseModel):
    """Caps and plausibility bounds that every reader applies to every frame it reads."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_pixels: int = Field(
        default=4096 * 4096, gt=0, le=89_478_485,
        description="Largest image (width x height) decoded; larger ones fail from their header, before decoding.",
    )
    max_file_bytes: int = Field(
        default=512 * 2**20, gt=0, description="Largest input file read, bytes; larger ones fail before reading."
    )
    min_focal_ratio: float = Field(
        default=0.1, gt=0, description="Smallest fx / width and fy / height (0.1: a field of view of 157 degrees)."
    )
    max_focal_ratio: float = Field(
        default=30.0, gt=0, description="Largest fx / width and fy / height (30: a field of view of 1.9 degrees)."
    )
    accept_camera: bool = Field(
        default=False, description="Accept a focal length or principal point outside the plausible bounds."
    )
    min_depth_m: float = Field(
        default=0.010, gt=0,
        description="A frame whose valid depth is all at or below this, metres, is in the wrong units.",
    )
    max_depth_m: float = Field(
        default=20.0, gt=0, description="A frame whose valid depth is all beyond this, metres, is in the wrong units."
    )
    accept_depth_units: bool = Field(
        default=False, description="Accept a frame whose depth is all nearer than min_depth_m or beyond max_depth_m."
    )

    @model_validator(mode="after")
    def _ordered(self) -> "FrameLimits":
        if self.min_focal_ratio >= self.max_focal_ratio:
            raise ValueError("min_focal_ratio must be below max_focal_ratio")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError("min_depth_m must be below max_depth_m")
        return self


DEFAULT_LIMITS = FrameLimits()

# How a user overrides a setting from the command line, for the messages.
_SETTING = "ingest.limits"


def check_pixels(width: int, height: int, source: str, limits: FrameLimits) -> None:
    """Fail against ``source`` when an image of ``width`` x ``height`` is over ``max_pixels``."""
    if width * height > limits.max_pixels:
        raise LimitExceeded(
            source,
            f"image is {width}x{height} ({width * height / 1e6:.1f} megapixels), over the limit of "
            f"{limits.max_pixels / 1e6:.1f} megapixels ({_SETTING}.max_pixels)",
        )


def check_camera(K: np.ndarray, width: int, height: int, source: str, limits: FrameLimits) -> None:
    """Fail against ``source`` when ``K``'s focal lengths or principal point cannot belong to a
    ``width`` x ``height`` pinhole image.

    A focal length is bounded by the field of view it gives: ``fx / width`` between
    ``min_focal_ratio`` and ``max_focal_ratio``. The principal point lies within the image
    (pixel centres from 0 to ``width - 1``, with half a pixel either side). Non-positive or
    non-finite values are left to :class:`~scenecomplete.model.CameraIntrinsics`, which always
    refuses them.
    """
    if limits.accept_camera:
        return
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    hint = f"set {_SETTING}.accept_camera=true to accept it"
    for name, focal, size, axis in (("fx", fx, width, "wide"), ("fy", fy, height, "tall")):
        if not (math.isfinite(focal) and focal > 0):
            continue
        low, high = limits.min_focal_ratio * size, limits.max_focal_ratio * size
        if not low <= focal <= high:
            raise InputError(
                source,
                f"focal length {name} = {focal:g} px is implausible for an image {size} px {axis} "
                f"(expected {low:g} to {high:g} px, a field of view between {_fov(high, size):.1f} and "
                f"{_fov(low, size):.1f} degrees); {hint}",
            )
    for name, centre, size in (("cx", cx, width), ("cy", cy, height)):
        if math.isfinite(centre) and not -0.5 <= centre <= size - 0.5:
            raise InputError(
                source,
                f"principal point {name} = {centre:g} px lies outside the image (0 to {size - 1} px); {hint}",
            )


def _fov(focal: float, size: int) -> float:
    return math.degrees(2 * math.atan(size / (2 * focal)))


def check_depth_units(depth_m: np.ndarray, source: str, limits: FrameLimits) -> None:
    """Fail against ``source`` when every valid depth of ``(H, W)`` metres is at or below
    ``min_depth_m`` or every one is beyond ``max_depth_m``: a file in other units than its
    layout says (metres stored as 16-bit integers read as millimetres, or a sensor's
    saturation value everywhere). A frame with no valid depth at all is left to the caller.
    """
    if limits.accept_depth_units:
        return
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if not valid.any():
        return
    values = depth_m[valid]
    nearest, farthest = float(values.min()), float(values.max())
    hint = f"set {_SETTING}.accept_depth_units=true to accept it"
    if farthest <= limits.min_depth_m:
        raise InputError(
            source,
            f"depth is not in millimetres: every valid depth reads as at most {farthest * 1000:g} mm "
            f"(limit {limits.min_depth_m * 1000:g} mm), as if it were stored in metres; {hint}",
        )
    if nearest > limits.max_depth_m:
        raise InputError(
            source,
            f"depth is not in millimetres: every valid depth reads as beyond {nearest:g} m "
            f"(limit {limits.max_depth_m:g} m), such as a sensor's saturation value everywhere; {hint}",
        )
