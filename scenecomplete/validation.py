"""Boundary checks shared by readers, the store and the CLI; each raises a precise InputError."""

from __future__ import annotations

import re

from scenecomplete.errors import InputError

_SCENE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")


def check_scene_id(scene_id: str, source: str) -> str:
    """A scene id becomes a storage key component: no separators, no ``..``, no oddities."""
    if not isinstance(scene_id, str) or not scene_id:
        raise InputError(source, "scene id is empty")
    if "/" in scene_id or "\\" in scene_id:
        raise InputError(source, f"scene id {scene_id!r} contains a path separator")
    if ".." in scene_id:
        raise InputError(source, f"scene id {scene_id!r} contains '..'")
    if not _SCENE_ID.match(scene_id):
        raise InputError(
            source,
            f"scene id {scene_id!r} must start with a letter or digit and contain only "
            "letters, digits, '.', '_' and '-' (at most 200 characters)",
        )
    return scene_id
