"""Merging the over-segmented regions into objects on the region adjacency graph.
"""

from __future__ import annotations

import heapq

import cv2
import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.params import TabletopParams
from scenecomplete.geometry.union_find import UnionFind


def colour_distance(rgb_a: ArrayLike, rgb_b: ArrayLike) -> np.ndarray:
    """Distance between ``(..., 3)`` RGB colours (0-255, e.g. region means) that tolerates
    shading: the chromaticity ``rgb / (r + g + b)`` difference (x100) plus a small
    log-intensity term, so a box's lit and shaded faces are close while a black and a white
    object are not. The chromaticity of dark colours is mostly noise, so it is damped by the
    darker colour's intensity. Returns ``(...)``."""
    rgb_a = np.asarray(rgb_a, np.float64)
    rgb_b = np.asarray(rgb_b, np.float64)
    total_a = np.maximum(rgb_a.sum(-1), 1.0)
    total_b = np.maximum(rgb_b.sum(-1), 1.0)
    chroma = 100.0 * np.linalg.norm(rgb_a / total_a[..., None] - rgb_b / total_b[..., None], axis=-1)
    darkness = np.minimum(1.0, np.minimum(total_a, total_b) / 180.0)
    lightness = 8.0 * np.abs(np.log((total_a / 3.0 + 12.0) / (total_b / 3.0 + 12.0)))
    return chroma * darkness + lightness


def occluding_steps(
    depth: np.ndarray, labels: np.ndarray, axis: int, params: TabletopParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H, W-1)`` (axis 1) or ``(H-1, W)`` (axis 0) bools: whether the boundary between the
    pixel and its next neighbour along ``axis`` is concave at the scale of a few pixels, and
    whether the first or the second side of it lies in front (occludes the other).

    Real sensors smooth a depth edge into a ramp several pixels wide, and the pixel-scale jump
    and crease tests miss it. Here each side's surface, seen ``normal_radius`` and twice that
    many pixels from the boundary (beyond the ramp), is extrapolated across it: where the
    other side lies *nearer* than that extrapolation by more than the depth-jump threshold,
    the boundary is an occlusion or a concave contact, as in the convexity criterion of LCCP
    at a wider support. A convex crease (a box's edge) or print on one surface does not
    trigger it, from either side. Only pairs whose samples all lie in the two regions count.
    """
    k = params.normal_radius
    d = np.moveaxis(depth, axis, -1)
    lab = np.moveaxis(labels, axis, -1)
    n = d.shape[-1]
    out = np.zeros(d.shape[:-1] + (n - 1,), bool)
    first_front, second_front = out.copy(), out.copy()
    if n < 4 * k + 2:
        return np.moveaxis(out, -1, axis), np.moveaxis(first_front, -1, axis), np.moveaxis(second_front, -1, axis)

    def at(offset: int, array: np.ndarray) -> np.ndarray:
        # Samples at u + offset for the boundaries between u and u+1, u in [2k, n-2k-2].
        return array[..., 2 * k + offset : n - 2 * k - 1 + offset]

    # Each side's surface from two samples k and 2k pixels from the boundary: beyond the ramp.
    a_outer, a_inner = at(-2 * k, d), at(-k, d)
    b_inner, b_outer = at(k + 1, d), at(2 * k + 1, d)
    la, lb = at(0, lab), at(1, lab)
    defined = (
        (la > 0) & (lb > 0) & (la != lb)
        & (at(-2 * k, lab) == la) & (at(-k, lab) == la) & (at(k + 1, lab) == lb) & (at(2 * k + 1, lab) == lb)
        & (a_outer > 0) & (a_inner > 0) & (b_inner > 0) & (b_outer > 0)
    )  # fmt: skip
    reach = (2 * k + 1) / k  # from the inner sample of one side to the inner sample of the other
    threshold = np.maximum(params.depth_edge_abs, params.depth_edge_rel * 0.5 * (a_inner + b_inner))
    b_nearer = b_inner < a_inner + reach * (a_inner - a_outer) - threshold
    a_nearer = a_inner < b_inner + reach * (b_inner - b_outer) - threshold
    inner = np.s_[..., 2 * k : n - 2 * k - 1]
    out[inner] = defined & (b_nearer | a_nearer)
    first_front[inner] = defined & a_nearer & ~b_nearer
    second_front[inner] = defined & b_nearer & ~a_nearer
    return np.moveaxis(out, -1, axis), np.moveaxis(first_front, -1, axis), np.moveaxis(second_front, -1, axis)


def merge_regions(
    labels: np.ndarray,
    *,
    depth: np.ndarray,
    height: np.ndarray | None,
    jump: np.ndarray,
    concave: np.ndarray,
    rgb: np.ndarray,
    fragment_pixels: int,
    params: TabletopParams,
) -> np.ndarray:
    """Merge regions of the adjacency graph (union-find, most similar pair first).

    A boundary is a *cut* when more than ``geometric_boundary`` of its pixel pairs lie on a depth
    jump or a concave crease; regions on either side of a cut stay apart. Across other
    boundaries, regions merge when their colours are alike. A fragment (under
    ``fragment_pixels``) is handled first: it joins a neighbour that encloses it or is of a
    similar colour (tiny ones join across colour edges too), unless the boundary is mostly a
    depth jump. The rules are :meth:`_RegionGraph.priority`.
    """
    if int(labels.max()) <= 1:
        return labels
    boundaries = _boundaries(labels, depth, jump, concave, params)
    if boundaries is None:
        return labels
    graph = _RegionGraph(labels, rgb, concave, height, *boundaries, fragment_pixels, params)
    graph.merge_all()
    return graph.relabelled(labels)


def _boundaries(
    labels: np.ndarray, depth: np.ndarray, jump: np.ndarray, concave: np.ndarray, params: TabletopParams
) -> tuple[dict[int, dict[int, np.ndarray]], np.ndarray] | None:
    """Boundary statistics of the ``(H, W)`` ``labels``' adjacent pairs, or None if no two
    regions touch.

    Returns ``adjacency[a][b]`` = (pixel pairs, of which on a jump, geometric (a jump, a concave
    crease or an occluding step), where a is in front, where b is in front), and ``(K+1,)``
    each region's whole outline (pairs with any other label, the background included).
    """
    count = int(labels.max())
    codes, n_jump, n_geometric, n_low_front, n_high_front = [], [], [], [], []
    perimeter = np.zeros(count + 1)
    occluding = {axis: occluding_steps(depth, labels, axis, params) for axis in (0, 1)}
    for axis, (first, second) in (
        (1, (np.s_[:, :-1], np.s_[:, 1:])),
        (0, (np.s_[:-1, :], np.s_[1:, :])),
    ):
        la, lb = labels[first], labels[second]
        differ = la != lb
        perimeter += np.bincount(la[differ], minlength=count + 1) + np.bincount(lb[differ], minlength=count + 1)
        across = differ & (la > 0) & (lb > 0)
        low, high = np.minimum(la[across], lb[across]), np.maximum(la[across], lb[across])
        codes.append(low.astype(np.int64) * (count + 1) + high)
        jumped = jump[first] | jump[second]
        n_jump.append(jumped[across])
        stepped, first_front, second_front = occluding[axis]
        n_geometric.append((jumped | concave[first] | concave[second] | stepped)[across])
        # Which side is in front: from the few-pixel steps, or from the pixel pair at a jump.
        d_first, d_second = depth[first], depth[second]
        apart = np.maximum(params.depth_edge_abs, params.depth_edge_rel * np.maximum(d_first, d_second))
        seen = (d_first > 0) & (d_second > 0)
        first_front = first_front | (seen & (d_first + apart < d_second))
        second_front = second_front | (seen & (d_second + apart < d_first))
        first_low = la[across] < lb[across]
        n_low_front.append(np.where(first_low, first_front[across], second_front[across]))
        n_high_front.append(np.where(first_low, second_front[across], first_front[across]))
    codes_all = np.concatenate(codes)
    if codes_all.size == 0:
        return None
    unique, inverse = np.unique(codes_all, return_inverse=True)
    totals = np.bincount(inverse).astype(np.float64)
    jumps = np.bincount(inverse, weights=np.concatenate(n_jump).astype(np.float64))
    geometric = np.bincount(inverse, weights=np.concatenate(n_geometric).astype(np.float64))
    low_front = np.bincount(inverse, weights=np.concatenate(n_low_front).astype(np.float64))
    high_front = np.bincount(inverse, weights=np.concatenate(n_high_front).astype(np.float64))
    adjacency: dict[int, dict[int, np.ndarray]] = {}
    for code, stats in zip(unique.tolist(), np.stack([totals, jumps, geometric, low_front, high_front], axis=1), strict=True):
        a, b = divmod(code, count + 1)
        adjacency.setdefault(a, {})[b] = stats
        adjacency.setdefault(b, {})[a] = stats[[0, 1, 2, 4, 3]]
    return adjacency, perimeter


def _solidity(pixels: float, hull: np.ndarray) -> float:
    # Pixel centres: the hull of a region's pixels is about half its outline short of its area.
    hull_area = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
    return float(pixels / hull_area)


class _RegionGraph:
    """The regions of one frame as they merge: each region's statistics (area, colour,
    concavity, top, convex hull, outline), the boundaries between them, and a queue of the
    pairs that may merge, most similar first."""

    def __init__(
        self,
        labels: np.ndarray,
        rgb: np.ndarray,
        concave: np.ndarray,
        height: np.ndarray | None,
        adjacency: dict[int, dict[int, np.ndarray]],
        perimeter: np.ndarray,
        fragment_pixels: int,
        params: TabletopParams,
    ) -> None:
        count = int(labels.max())
        flat = labels.ravel()
        self.area = np.bincount(flat, minlength=count + 1).astype(np.float64)
        self.rgb_sum = np.stack(
            [np.bincount(flat, weights=rgb[..., c].ravel().astype(np.float64), minlength=count + 1) for c in range(3)],
            1,
        )
        # Concave pixels inside each region: the inner surface of a bowl or a cup curves away.
        self.concave_sum = np.bincount(flat, weights=concave.ravel().astype(np.float64), minlength=count + 1)
        # How high each region reaches above the table (95th percentile: noise), for the rims.
        self.top = np.full(count + 1, np.nan)
        # Each region's convex hull (pixel coordinates), for the silhouette a merge would make.
        self.hulls: dict[int, np.ndarray] = {}
        for label, box in enumerate(ndimage.find_objects(labels), start=1):
            if box is None:
                continue
            inside = labels[box] == label
            if height is not None:
                self.top[label] = np.percentile(height[box][inside], 95)
            v, u = np.nonzero(inside)
            pixels = np.column_stack([u + box[1].start, v + box[0].start]).astype(np.int32)
            self.hulls[label] = cv2.convexHull(pixels).reshape(-1, 2)
        self.adjacency = adjacency
        self.perimeter = perimeter
        self.fragment_pixels = fragment_pixels
        self.params = params
        self.merged = UnionFind(count + 1)
        self.version = np.zeros(count + 1, np.int64)
        self.heap: list[tuple[float, int, int, int, int]] = []

    def union_solidity(self, a: int, b: int) -> float:
        return _solidity(self.area[a] + self.area[b], cv2.convexHull(np.concatenate([self.hulls[a], self.hulls[b]])))

    def completes(self, a: int, b: int) -> bool:
        """Whether the union of two regions is a compact silhouette at least as convex as the
        less convex of the two: print on a box fills the box's outline, while two objects side
        by side leave a notch between them that neither had."""
        union = self.union_solidity(a, b)
        parts = min(_solidity(self.area[a], self.hulls[a]), _solidity(self.area[b], self.hulls[b]))
        return union >= self.params.convex_merge_solidity and union >= parts - self.params.solidity_tolerance

    def level_rims(self, a: int, b: int) -> bool:
        """Whether two regions reach the same height, as a container's far rim, seen over its
        near one, does (within 2 cm or a fifth of it); an object standing behind another
        has a top of its own. True without a table to measure from."""
        top = self.top
        if np.isnan(top[a]) or np.isnan(top[b]):
            return True
        return abs(top[a] - top[b]) <= max(0.02, 0.2 * max(top[a], top[b]))

    def priority(self, a: int, b: int) -> float | None:
        """Merge priority of two current regions (lower first), None if they must stay apart."""
        params, area, perimeter = self.params, self.area, self.perimeter
        total, jumped, geometric, a_front, b_front = self.adjacency[a][b]
        jump_fraction = jumped / total
        cut = geometric / total > params.geometric_boundary
        distance = float(colour_distance(self.rgb_sum[a] / area[a], self.rgb_sum[b] / area[b]))
        small = a if area[a] <= area[b] else b
        if area[small] < self.fragment_pixels and jump_fraction <= params.jump_boundary:
            # A fragment joins a neighbour of its colour that it lies along (a sliver between
            # creases) or, across a boundary with no depth jump at all, one that surrounds it
            # (print on a box, a highlight) or any neighbour when it is tiny. A small region of
            # another colour at a crease or a step is a small object of its own (a fork on a
            # plate), and so is one that only touches a neighbour at a point.
            seamless = jump_fraction <= 0.1
            enclosed = seamless and total / max(1.0, perimeter[small]) >= 0.6
            tiny = seamless and not cut and area[small] < self.fragment_pixels / 4
            alike = distance < 2 * params.colour_merge and total >= params.part_shared * perimeter[small]
            if enclosed or tiny or alike:
                # Fragments first, smallest and most similar first; the boundary length favours
                # the neighbour that surrounds the fragment.
                return -1e6 + area[small] + distance - total / 10.0
        if not cut and distance < params.colour_merge:
            return distance
        behind = a if b_front > a_front else b
        if (
            cut
            and max(a_front, b_front) > 2 * min(a_front, b_front)
            and distance < params.seen_into_colour_merge
            and self.concave_sum[behind] >= params.seen_into_concavity * area[behind]
            and self.union_solidity(a, b) >= params.seen_into_solidity
            and (jump_fraction < 0.5 or self.level_rims(a, b))
        ):
            # Seen into: the inside of a bowl or a cup lies behind its front wall, across the
            # rim, is of its colour and curves away (concave); together the two make one convex
            # silhouette. An object standing behind another is convex, and where the rim is a
            # depth jump, a container's far rim is as high as its near one, while an object
            # behind has a top of its own.
            return params.colour_merge + distance
        if not cut and total >= params.convex_merge_shared * perimeter[small] and self.completes(a, b):
            # Print, labels and the faces of one box differ in colour but join without a step
            # or a concave crease along much of their outline, and together they complete one
            # compact silhouette; two objects side by side leave a notch between them, and two
            # that touch at a corner share little outline. After the colour matches.
            return params.colour_merge + distance
        # A concave crease without a depth step between regions of one and the same colour is
        # most often a joint of one object (a drill's handle, a bottle's neck), not two objects;
        # so is a much smaller part of a similar colour there (a cap, a mug's handle), which
        # sits on its body along part of its outline, where a tool lying against a bottle
        # touches it at its tip.
        if jump_fraction <= 0.2 and distance < params.crease_colour_merge:
            return distance
        if (
            jump_fraction <= 0.2
            and area[small] < params.part_fraction * (area[a] + area[b] - area[small])
            and distance < 2 * params.colour_merge
            and total >= params.part_shared * perimeter[small]
        ):
            return params.colour_merge + distance
        return None

    def push(self, a: int, b: int) -> None:
        p = self.priority(a, b)
        if p is not None:
            heapq.heappush(self.heap, (p, a, b, int(self.version[a]), int(self.version[b])))

    def merge(self, a: int, b: int) -> None:
        """Merge b into a: sum statistics, combine boundaries, re-score a's boundaries."""
        adjacency = self.adjacency
        self.merged.union(a, b)
        self.hulls[a] = cv2.convexHull(np.concatenate([self.hulls[a], self.hulls.pop(b)])).reshape(-1, 2)
        self.area[a] += self.area[b]
        self.rgb_sum[a] += self.rgb_sum[b]
        self.concave_sum[a] += self.concave_sum[b]
        self.top[a] = np.fmax(self.top[a], self.top[b])
        self.perimeter[a] += self.perimeter[b] - 2 * adjacency[a][b][0]
        self.version[a] += 1
        for c, stats in adjacency.pop(b).items():
            if c == a:
                continue
            towards_b = adjacency[c].pop(b)
            adjacency[a][c] = adjacency[a][c] + stats if c in adjacency[a] else stats.copy()
            adjacency[c][a] = adjacency[c][a] + towards_b if a in adjacency[c] else towards_b.copy()
        del adjacency[a][b]
        for c in list(adjacency[a]):
            self.push(a, c)

    def merge_all(self) -> None:
        """Merge the most similar pair while any pair may merge."""
        for a, neighbours in self.adjacency.items():
            for b in neighbours:
                if a < b:
                    self.push(a, b)
        while self.heap:
            _, a, b, va, vb = heapq.heappop(self.heap)
            merged, version = self.merged, self.version
            if not merged.is_root(a) or not merged.is_root(b) or version[a] != va or version[b] != vb:
                continue  # stale: one side merged or changed since this entry was pushed
            self.merge(a, b)

    def relabelled(self, labels: np.ndarray) -> np.ndarray:
        """``labels`` with each merged set as one label, 1..K in order of their roots."""
        _, compact = np.unique(self.merged.roots(), return_inverse=True)
        # Label 0 is its own root and the smallest, so it stays 0.
        return compact.astype(np.int32)[labels]
