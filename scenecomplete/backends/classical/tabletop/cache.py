"""The tabletop analysis, cached per frame and parameters: the enumerator and the segmenter
of one run share one analysis.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np

from scenecomplete.backends.classical.tabletop.analysis import analyze_tabletop
from scenecomplete.backends.classical.tabletop.params import TabletopParams
from scenecomplete.backends.classical.tabletop.result import TabletopAnalysis
from scenecomplete.model import RGBDFrame

_CACHE: OrderedDict[str, TabletopAnalysis] = OrderedDict()
_CACHE_LOCK = threading.Lock()
_CACHE_SIZE = 8


def frame_digest(frame: RGBDFrame, params: TabletopParams) -> str:
    """Content key of a frame and the analysis parameters (blake2b of the arrays and JSON)."""
    digest = hashlib.blake2b(digest_size=16)
    for array in (frame.depth, frame.rgb):
        digest.update(str(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    digest.update(frame.intrinsics.model_dump_json().encode())
    digest.update(params.model_dump_json().encode())
    return digest.hexdigest()


def cached_tabletop_analysis(frame: RGBDFrame, params: TabletopParams | None = None) -> TabletopAnalysis:
    """:func:`analyze_tabletop` through a small per-process LRU keyed by content, so that the
    enumerator and the segmenter of one frame analyse it once. Thread-safe; the analysis is
    immutable (its masks are read-only)."""
    params = params or TabletopParams()
    key = frame_digest(frame, params)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    analysis = analyze_tabletop(frame, params)
    for obj in analysis.objects:
        for array in (obj.mask, obj.extent, obj.rgb):
            array.setflags(write=False)
    if analysis.table_plane is not None:
        analysis.table_plane.setflags(write=False)
    with _CACHE_LOCK:
        _CACHE[key] = analysis
        _CACHE.move_to_end(key)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return analysis


def clear_tabletop_cache() -> None:
    """Forget every cached analysis (for tests and memory-bound workers)."""
    with _CACHE_LOCK:
        _CACHE.clear()
