"""Geometric analysis of a tabletop RGB-D frame, shared by the classical enumerate and segment.

The stages, one module each (:mod:`.analysis` runs them in order and says why each is there):

- :mod:`.params`: the parameters, and the depth noise they scale with;
- :mod:`.support`: the table plane, its extent, and which pixels stand on it;
- :mod:`.cues`: depth jumps, concave creases and colour edges, for the over-segmentation;
- :mod:`.merge`: regions merged into objects on the region adjacency graph;
- :mod:`.bridge`: pieces of one object that a nearer object cuts apart, joined;
- :mod:`.keep`: which regions are objects, and which are what lies around the table;
- :mod:`.complete`: masks completed with the pixels the depth left out;
- :mod:`.describe`: a confidence, a colour name and a shape name per object;
- :mod:`.cache`: one analysis per frame and parameters, shared by the stages of a run.
"""

from scenecomplete.backends.classical.tabletop.analysis import analyze_tabletop, subsample_frame
from scenecomplete.backends.classical.tabletop.cache import (
    cached_tabletop_analysis,
    clear_tabletop_cache,
    frame_digest,
)
from scenecomplete.backends.classical.tabletop.describe import (
    colour_names_of_pixels,
    dominant_colour,
    fit_circle,
    fit_sphere,
    lit_colour,
    shape_name,
)
from scenecomplete.backends.classical.tabletop.merge import colour_distance
from scenecomplete.backends.classical.tabletop.params import TabletopParams, noise_sigma
from scenecomplete.backends.classical.tabletop.result import TabletopAnalysis, TabletopObject

__all__ = [
    "TabletopAnalysis",
    "TabletopObject",
    "TabletopParams",
    "analyze_tabletop",
    "cached_tabletop_analysis",
    "clear_tabletop_cache",
    "colour_distance",
    "colour_names_of_pixels",
    "dominant_colour",
    "fit_circle",
    "fit_sphere",
    "frame_digest",
    "lit_colour",
    "noise_sigma",
    "shape_name",
    "subsample_frame",
]
