"""The real frames' own ground truth, where a frame folder has any (``gt/``: object count,
instance or foreground labels, the frame's source), read for :mod:`scenecomplete.benchmark.realdata`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenecomplete.datasets.io import join_url, read_json, read_label_image
from scenecomplete.errors import InputError
from scenecomplete.storage.s3 import url_to_fs


@dataclass(frozen=True)
class FrameTruth:
    """What a real frame's ``gt/`` folder says.

    Attributes:
        counted: objects on the table (``n_objects``, else ``n_objects_by_eye``), or None.
        count_field: which of the two gave ``counted``.
        source: the source repository (``info.json``'s ``source_repo``), else the folder prefix.
        sensor: as ``info.json`` names it ("" when absent).
        instance: ``(H, W)`` int, 0 background, 1..N objects, or None.
        foreground: ``(H, W)`` bool, or None.
    """

    counted: int | None
    count_field: str | None
    source: str
    sensor: str = ""
    instance: np.ndarray | None = field(default=None, repr=False)
    foreground: np.ndarray | None = field(default=None, repr=False)


SOURCE_PREFIXES = ("ucn_demo", "deepim_demo", "6dofgn", "gqcnn_primesense_clutter", "scenecomplete_example")


def source_from_name(scene_id: str) -> str:
    """The source a frame folder's name prefix names (``"ucn_demo_000003"`` -> ``"ucn_demo"``)."""
    for prefix in SOURCE_PREFIXES:
        if scene_id.startswith(prefix):
            return prefix
    return scene_id.rsplit("_", 1)[0] if "_" in scene_id else scene_id


def read_frame_truth(folder_url: str, scene_id: str, shape: tuple[int, int]) -> FrameTruth:
    """The ``gt/`` folder of a frame folder; missing files are simply absent truth.

    Args:
        folder_url: the frame folder.
        scene_id: its scene id (the fallback for the source).
        shape: ``(H, W)`` of the frame; a mask of another size is an :class:`InputError`.
    """
    info_url = join_url(folder_url, "gt", "info.json")
    info: dict[str, Any] = read_json(info_url) if _exists(info_url) else {}
    counted, count_field = None, None
    for key in ("n_objects", "n_objects_by_eye"):
        if info.get(key) is not None:
            counted, count_field = int(info[key]), key
            break
    instance = _optional_label(join_url(folder_url, "gt", "instance.png"), shape)
    foreground = _optional_label(join_url(folder_url, "gt", "foreground_mask.png"), shape)
    return FrameTruth(
        counted=counted,
        count_field=count_field,
        source=str(info.get("source_repo") or source_from_name(scene_id)),
        sensor=str(info.get("sensor") or ""),
        instance=None if instance is None else instance.astype(np.int64),
        foreground=None if foreground is None else foreground > 0,
    )


def _exists(url: str) -> bool:
    fs, path = url_to_fs(url)
    return fs.exists(path)


def _optional_label(url: str, shape: tuple[int, int]) -> np.ndarray | None:
    """A label image that may be absent; one that is there but unreadable is an error."""
    if not _exists(url):
        return None
    image = read_label_image(url)
    if image.shape != tuple(shape):
        raise InputError(url, f"mask is {image.shape[1]}x{image.shape[0]}, the frame {shape[1]}x{shape[0]}")
    return image
