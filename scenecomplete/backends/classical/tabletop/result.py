"""What the tabletop analysis returns: the table plane and the objects standing on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class TabletopObject:
    """One object found above the table.

    Attributes:
        mask: ``(H, W)`` bool visible mask (includes colour-completed pixels without depth).
        score: confidence in [0, 1] from boundary strength, size and compactness.
        colour: basic colour name ("red", ..., "grey", "black").
        shape: rough shape name ("box", "cylinder", "round object", "elongated object",
            "flat object", "object").
        extent: ``(3,)`` metres: footprint major, footprint minor, height above the table (a PCA
            extent of the visible points when there is no table).
        rgb: ``(3,)`` mean colour of the object's lit half (its brighter pixels), 0-255.
    """

    mask: np.ndarray
    score: float
    colour: str
    shape: str
    extent: np.ndarray
    rgb: np.ndarray

    @property
    def name(self) -> str:
        """The prompt this object would get from a describer: ``"red box"``."""
        return f"{self.colour} {self.shape}"


@dataclass(frozen=True, eq=False)
class TabletopAnalysis:
    """Result of :func:`analyze_tabletop`.

    Attributes:
        table_plane: ``(4,)`` plane ``n . x + d = 0``, camera frame, normal up (``d > 0``),
            or None when no table was found.
        objects: best score first; masks are pairwise disjoint.
        message: what was found, for logs and the segmentation's message.
    """

    table_plane: np.ndarray | None
    objects: list[TabletopObject]
    message: str
