"""Completing the masks with the pixels the depth threshold or the sensor left out.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.cues import label_components
from scenecomplete.backends.classical.tabletop.merge import colour_distance
from scenecomplete.backends.classical.tabletop.params import TabletopParams


def complete_masks(
    labels: np.ndarray,
    valid: np.ndarray,
    table_pixels: np.ndarray,
    rgb: np.ndarray,
    params: TabletopParams,
) -> np.ndarray:
    """Grow object labels into pixels without depth and into the object's lowest millimetres.

    Candidates are unlabelled pixels within ``fill_radius`` of an object that have no depth or
    lie at table height. Each takes its nearest object's label when its colour is closer to the
    colour of that object nearby than to the colour of the table nearby (both as local means,
    so a textured object or a lit table still compare like with like).
    """
    radius = params.fill_radius
    if radius == 0:
        return labels
    distance, (iv, iu) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    reachable = (labels == 0) & (distance <= radius)
    candidates = reachable & (~valid | table_pixels)
    if not candidates.any():
        return labels
    rgb = rgb.astype(np.float32)
    window = (4 * radius + 1, 4 * radius + 1)

    def local_mean(where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = where.astype(np.float32)
        n = cv2.boxFilter(w, -1, window, normalize=False, borderType=cv2.BORDER_CONSTANT)
        s = cv2.boxFilter(rgb * w[..., None], -1, window, normalize=False, borderType=cv2.BORDER_CONSTANT)
        return s / np.maximum(n, 1.0)[..., None], n

    object_colour, _ = local_mean(labels > 0)
    # Table colour from table pixels not right at an object (those may be its bottom strip).
    table_colour, table_count = local_mean(table_pixels & ~reachable)
    cv, cu = np.nonzero(candidates)
    nv, nu = iv[cv, cu], iu[cv, cu]  # each candidate's nearest object pixel
    colour = rgb[cv, cu]
    to_object = colour_distance(colour, object_colour[nv, nu])  # that object's colour around there
    to_table = np.where(table_count[cv, cu] > 0, colour_distance(colour, table_colour[cv, cu]), np.inf)
    take = (to_object < to_table) & (to_object < 3 * params.colour_merge)
    grown = labels.copy()
    grown[cv[take], cu[take]] = labels[nv[take], nu[take]]
    # Keep only pixels connected to their object through taken pixels: a lone pixel of object
    # colour across a strip of table stays table.
    connected = label_components(grown > 0, min_pixels=1)
    owned = np.zeros(int(connected.max()) + 1, bool)
    owned[np.unique(connected[labels > 0])] = True
    grown[(grown > 0) & ~owned[connected]] = 0
    return grown
