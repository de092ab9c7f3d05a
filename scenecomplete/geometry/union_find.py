"""Disjoint sets (union-find) over the integers ``0 .. n - 1``: which regions have merged.

Region merging (the classical segmenter's adjacency graph, the bridging of an object's cut
pieces) joins labels pairwise and asks, often, whether two labels are already one. Path
halving keeps each ``find`` near constant time; ``union`` keeps the root the caller names,
since a merge folds the region it absorbs into one whose statistics it then updates.
"""

from __future__ import annotations

import numpy as np


class UnionFind:
    """Disjoint sets of ``0 .. size - 1``, each element alone at first."""

    def __init__(self, size: int) -> None:
        if size < 0:
            raise ValueError(f"a union-find holds a non-negative number of elements, got {size}")
        self._parent = list(range(size))

    def __len__(self) -> int:
        return len(self._parent)

    def find(self, x: int) -> int:
        """The root (representative) of ``x``'s set."""
        parent = self._parent
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def is_root(self, x: int) -> bool:
        """Whether ``x`` represents its set (no merge has folded it into another)."""
        return self._parent[x] == x

    def same(self, a: int, b: int) -> bool:
        """Whether ``a`` and ``b`` are in one set."""
        return self.find(a) == self.find(b)

    def union(self, keep: int, absorb: int) -> int:
        """Join the sets of ``keep`` and ``absorb``; the root of ``keep``'s set stays the root."""
        root, other = self.find(keep), self.find(absorb)
        if other != root:
            self._parent[other] = root
        return root

    def roots(self) -> np.ndarray:
        """``(size,)`` int64: each element's root, a lookup table that relabels a label image."""
        return np.fromiter((self.find(x) for x in range(len(self._parent))), dtype=np.int64, count=len(self._parent))
