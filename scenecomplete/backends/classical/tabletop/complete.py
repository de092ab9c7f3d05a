"""Completing the masks with the pixels the depth threshold or the sensor left out."""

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
    return _fill_enclosed(grown, table_pixels, rgb, params)


def _fill_enclosed(labels: np.ndarray, table_pixels: np.ndarray, rgb: np.ndarray, params: TabletopParams) -> np.ndarray:
    """Fill the holes of the object masks that have the colour of the object around them.

    A plate's or a tray's floor lies at the table's height, so the depth threshold leaves only
    the rim. The table seen through a hoop or a roll of tape lies there as well, but has the
    table's colour. Each hole (unlabelled pixels that the masks enclose; ``labels`` ``(H, W)``
    int) goes to the object that bounds most of it when its mean colour is closer to that
    object's colour beside the hole than to the table's (``table_pixels``) outside the object.
    """
    objects = labels > 0
    holes, count = ndimage.label(ndimage.binary_fill_holes(objects) & ~objects)
    if count == 0:
        return labels
    band = params.fill_radius
    object_boxes = ndimage.find_objects(labels)
    colours = rgb.astype(np.float64)
    filled = labels.copy()
    for index, hole_box in enumerate(ndimage.find_objects(holes), start=1):
        window = _grown_box(hole_box, 1, labels.shape)
        hole = holes[window] == index
        bounding = labels[window][_dilated(hole, 1) & ~hole]
        owner = int(np.bincount(bounding[bounding > 0]).argmax())
        box = object_boxes[owner - 1]
        assert box is not None  # the owner bounds the hole, so it has pixels
        window = _grown_box(box, 2 * band, labels.shape)
        hole = holes[window] == index
        owned = labels[window] == owner
        beside_hole = owned & _dilated(hole, band)
        outside = table_pixels[window] & _dilated(owned, 2 * band) & ~ndimage.binary_fill_holes(owned)
        if not outside.any():
            continue
        colour = colours[window][hole].mean(0)
        to_object = colour_distance(colour, colours[window][beside_hole].mean(0))
        to_table = colour_distance(colour, colours[window][outside].mean(0))
        if to_object < to_table and to_object < 3 * params.colour_merge:
            filled[window][hole] = owner
    return filled


def _grown_box(box: tuple[slice, ...], margin: int, shape: tuple[int, ...]) -> tuple[slice, ...]:
    return tuple(
        slice(max(0, b.start - margin), min(size, b.stop + margin)) for b, size in zip(box, shape, strict=True)
    )


def _dilated(mask: np.ndarray, px: int) -> np.ndarray:
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), disc).astype(bool)
