"""UnionFind: sets join, the named root survives, and roots relabel a label image."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.geometry.union_find import UnionFind


def test_every_element_starts_alone():
    sets = UnionFind(4)
    assert len(sets) == 4
    assert [sets.find(x) for x in range(4)] == [0, 1, 2, 3]
    assert all(sets.is_root(x) for x in range(4))
    assert not sets.same(0, 1)


def test_union_keeps_the_named_root_and_joins_transitively():
    sets = UnionFind(6)
    assert sets.union(3, 1) == 3
    assert sets.union(3, 5) == 3
    assert sets.union(4, 1) == 4  # 1's set (rooted at 3) is folded into 4's
    assert sets.same(1, 5) and sets.same(4, 3)
    assert not sets.is_root(3) and sets.is_root(4)
    assert not sets.same(0, 2)
    assert sets.union(5, 3) == 4  # already one set: nothing changes
    assert sets.roots().tolist() == [0, 4, 2, 4, 4, 4]


def test_roots_relabel_a_label_image():
    labels = np.array([[0, 1, 1], [2, 2, 3]])
    sets = UnionFind(4)
    sets.union(1, 3)
    assert sets.roots()[labels].tolist() == [[0, 1, 1], [2, 2, 1]]


def test_a_long_chain_stays_correct():
    sets = UnionFind(10_000)
    for x in range(1, 10_000):
        sets.union(x, x - 1)
    assert sets.find(0) == 9_999 and sets.same(0, 5_000)


def test_a_negative_size_is_refused():
    with pytest.raises(ValueError, match="non-negative"):
        UnionFind(-1)
