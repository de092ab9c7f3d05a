"""Where the real development frames are, for tests that read them (and skip without them).

The frames are evaluation-only and never copied into the repository: they sit in the shared
folder beside the checkout, or wherever ``SCENECOMPLETE_REALDATA`` points.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def realdata_root() -> Path:
    """The folder of real frames (``<id>/rgb.png``, ``depth.png``, ``cam_K.txt``, ``gt/``)."""
    default = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
    return Path(os.environ.get("SCENECOMPLETE_REALDATA", default))


def require_realdata() -> Path:
    """:func:`realdata_root`, or skip the calling test when no real frames are there."""
    root = realdata_root()
    if not any(root.glob("*/rgb.png")):
        pytest.skip(f"no real frames at {root} (set SCENECOMPLETE_REALDATA)")
    return root
