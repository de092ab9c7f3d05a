"""Which regions are objects: big enough, standing over the table, not what lies around it.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.params import TabletopParams


def drop_weak_regions(
    labels: np.ndarray,
    height: np.ndarray | None,
    unlike_table: np.ndarray,
    within_table: np.ndarray,
    image_edge: np.ndarray,
    params: TabletopParams,
    *,
    min_pixels: int,
) -> np.ndarray:
    """Relabel 1..K keeping regions with at least ``min_pixels`` that stand over the table
    (``min_over_table`` of them) and rise ``min_object_height`` above it (flat specks of table
    noise do not) or, flat, mostly differ from the table's colour (twice the pixels needed:
    colour alone is weaker evidence). A region touching ``image_edge`` (``(H, W)`` bool, the image's outer pixels)
    is dropped when it barely rises above the table, when it reaches the height limit, or when
    a tenth of it lies beyond the table's extent."""
    count = int(labels.max())
    if count == 0:
        return labels
    area = np.bincount(labels.ravel(), minlength=count + 1)
    keep = area >= max(1, min_pixels)
    keep[0] = False
    if height is not None:
        # How high a region rises, robustly: a speck of depth noise on a dark table has a
        # few high pixels, an object most of its pixels.
        rise = np.zeros(count + 1)
        for label, box in enumerate(ndimage.find_objects(labels), start=1):
            if box is not None and keep[label]:
                rise[label] = np.percentile(height[box][labels[box] == label], 90)
        tall = rise >= params.min_object_height
        coloured = np.bincount(labels.ravel(), weights=unlike_table.ravel().astype(np.float64), minlength=count + 1)
        flat_object = (coloured >= 0.6 * area) & (area >= 2 * min_pixels)
        over = np.bincount(labels.ravel(), weights=within_table.ravel().astype(np.float64), minlength=count + 1)
        beyond = keep & tall & (over < params.min_over_table * area)
        keep &= (tall | flat_object) & (over >= params.min_over_table * area)
        # Cut by the image's edge, a region is often what lies around the workspace: the
        # benches around a mat, a shelf or wall behind the table, a robot's gripper.
        at_edge = np.bincount(labels.ravel(), weights=image_edge.ravel().astype(np.float64), minlength=count + 1) > 0
        for label in np.nonzero(keep & at_edge)[0].tolist():
            standing = height[(labels == label) & (height > params.min_height)]
            top = np.percentile(standing, 95) if standing.size else 0.0
            if top < 2 * params.min_object_height:  # flat: the table's own texture, a bench
                keep[label] = False
            elif (
                top > 0.9 * params.max_height  # goes on above the workspace: a wall, a person
                or over[label] < 0.9 * area[label]  # partly beyond the table's extent
            ):
                keep[label] = False
                beyond[label] = True
        # What the things around the workspace reach over the table (a gripper's fingers over
        # the mat, a shelf's front) is cut from them by their own print or a crease, and stands
        # over the table; it is theirs where the two surfaces meet without a step.
        keep &= ~_touching(labels, height, beyond, keep)
    relabel = np.zeros(count + 1, np.int32)
    relabel[keep] = np.arange(1, keep.sum() + 1, dtype=np.int32)
    return relabel[labels]


def _touching(labels: np.ndarray, height: np.ndarray, sources: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """``(K+1,)`` bool: the ``candidates`` regions that meet a ``sources`` region (both
    ``(K+1,)`` bool over the labels of ``(H, W)`` ``labels``) along a boundary of which at least
    a third, and 5 pixel pairs, joins the two at the same ``height`` (``(H, W)``, metres; within
    1 cm): one surface continuing, not one object in front of another."""
    count = len(sources) - 1
    touching = np.zeros(count + 1, bool)
    if not sources.any() or not candidates.any():
        return touching
    shared = np.zeros((count + 1, count + 1))
    level = np.zeros((count + 1, count + 1))
    for first, second in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        la, lb = labels[first], labels[second]
        across = (la != lb) & (la > 0) & (lb > 0)
        a, b = la[across], lb[across]
        same = np.abs(height[first][across] - height[second][across]) < 0.01
        np.add.at(shared, (a, b), 1.0)
        np.add.at(level, (a, b), same.astype(np.float64))
    shared += shared.T
    level += level.T
    meets = (level >= 5) & (level >= shared / 3.0)
    touching = candidates & meets[:, sources].any(axis=1)
    touching[0] = False
    return touching
