"""The upstream SceneComplete input layout: one folder per frame.

A frame folder holds::

    rgb.png      8-bit colour
    depth.png    16-bit depth, millimetres (0 = no return)
    cam_K.txt    3x3 intrinsic matrix, pixels, whitespace-separated

The dataset URL is either one such folder (one scene, named after the folder) or a folder of
such folders (one scene each). There is no ground truth in this layout.
"""

from __future__ import annotations

import hashlib
import re
import threading
import unicodedata
from collections import Counter

from scenecomplete.datasets.base import DatasetReader
from scenecomplete.datasets.io import (
    build_frame,
    join_url,
    list_children,
    read_depth,
    read_matrix_text,
    read_rgb,
)
from scenecomplete.errors import InputError
from scenecomplete.model import SceneSample
from scenecomplete.storage.s3 import url_to_fs
from scenecomplete.validation import check_scene_id

RGB_FILE = "rgb.png"
DEPTH_FILE = "depth.png"
CAMERA_FILE = "cam_K.txt"
FRAME_FILES = (RGB_FILE, DEPTH_FILE, CAMERA_FILE)

METRES_PER_DEPTH_UNIT = 0.001  # depth.png is in millimetres

_NOT_IN_SCENE_ID = re.compile(r"[^A-Za-z0-9._-]+")


def sanitise_scene_id(folder_name: str, source: str) -> str:
    """A valid scene id made from a folder name: odd characters become ``_``.

    ``"my scene (1)"`` becomes ``"my_scene_1"``. A name with no letter or digit to keep (such as
    ``"---"``) cannot name a scene and is an :class:`InputError` against ``source``.
    """
    candidate = _NOT_IN_SCENE_ID.sub("_", folder_name)
    candidate = re.sub(r"\.{2,}", ".", candidate)  # '..' reads as a parent directory in a key
    candidate = candidate.lstrip("._-").rstrip("_")[:200]
    if not candidate:
        raise InputError(
            source,
            f"folder name {folder_name!r} cannot be made into a scene id: it needs at least one "
            "letter or digit",
        )
    return check_scene_id(candidate, source)


def assign_scene_ids(folder_names: list[str]) -> dict[str, str]:
    """A distinct scene id for every folder name, so one odd folder never stops a dataset.

    A name that is a valid id is its own id. Otherwise it is sanitised (``"my scene (1)"`` ->
    ``"my_scene_1"``), and where that meets another folder's id, or no letter or digit is left
    (``"日本語"``, ``"(!)"``), a digest of the name tells them apart: ``"my_scene_1-3fa2b9c0"``,
    ``"scene-0c1d2e3f"``. A suffix rather than an error or a listing order: each id depends
    only on its folder's name and on which names collide, so it is the same on every machine
    and every rerun (a committed scene is found again), and the frame's source URL in the
    manifest names the folder.
    """
    sanitised = {name: _sanitised_or_none(name) for name in folder_names}
    taken = [candidate for candidate in sanitised.values() if candidate is not None]
    ids: dict[str, str] = {}
    for name in folder_names:
        candidate = sanitised[name]
        if candidate is None:
            candidate = f"scene-{_name_digest(name)}"
        elif candidate != name and taken.count(candidate) > 1:
            candidate = f"{candidate[:190]}-{_name_digest(name)}"
        ids[name] = candidate
    # A digest can only meet a folder literally named like it (or, vanishingly, another digest).
    counts = Counter(ids.values())
    for name, scene_id in ids.items():
        if counts[scene_id] > 1 and scene_id != name:
            ids[name] = f"{(sanitised[name] or 'scene')[:160]}-{_name_digest(name, 32)}"
    return ids


def _sanitised_or_none(folder_name: str) -> str | None:
    try:
        return sanitise_scene_id(folder_name, folder_name)
    except InputError:
        return None


def _name_digest(folder_name: str, length: int = 8) -> str:
    # NFC first: macOS stores names decomposed, Linux as typed; both must give one id.
    return hashlib.sha256(unicodedata.normalize("NFC", folder_name).encode()).hexdigest()[:length]


def _is_frame_folder(names: set[str]) -> bool:
    """A folder is a frame when it holds any of the frame files; a missing one is then an error
    at read time, which names it, instead of the frame silently vanishing from the listing."""
    return bool(names & set(FRAME_FILES))


class UpstreamReader(DatasetReader):
    """Frames in the upstream SceneComplete layout (see the module docstring).

    Args:
        url: a frame folder, or a folder whose immediate subfolders are frame folders.
    """

    name = "upstream"

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self._folders: dict[str, str] | None = None  # listed once, on first use
        self._lock = threading.Lock()

    def __reduce__(self):  # travels to another worker as its arguments, not its lock and caches
        return (type(self), (self.url,), {"limits": self.limits})

    @classmethod
    def detect(cls, url: str) -> bool:
        """True when all three frame files are in ``url`` or in one of its immediate subfolders.

        A frame file that is a folder still counts: reading it then says so, naming it.
        """
        try:
            fs, root = url_to_fs(str(url))
            required = set(FRAME_FILES)
            children = list_children(fs, root)
            if required <= {name for name, _ in children}:
                return True
            for name, is_dir in children:
                if is_dir and required <= {n for n, _ in list_children(fs, f"{root}/{name}")}:
                    return True
        except (OSError, ValueError):  # an unreachable or odd URL is simply not this layout
            return False
        return False

    @classmethod
    def near_miss(cls, url: str) -> InputError | None:
        """A folder holding some of the frame files but not all: the first missing one."""
        try:
            fs, root = url_to_fs(str(url))
            present = {name for name, _ in list_children(fs, root)}
        except (OSError, ValueError):
            return None
        missing = [name for name in FRAME_FILES if name not in present]
        if not present & set(FRAME_FILES) or not missing:
            return None
        return InputError(
            join_url(str(url), missing[0]),
            f"file does not exist (a frame folder holds {', '.join(FRAME_FILES)}; this one lacks {', '.join(missing)})",
        )

    def _scene_folders(self) -> dict[str, str]:
        """Scene id -> frame folder URL; lists folders, reads no file."""
        with self._lock:
            if self._folders is None:
                self._folders = self._list_scene_folders()
            return self._folders

    def _list_scene_folders(self) -> dict[str, str]:
        children = list_children(self.fs, self.root)
        if _is_frame_folder({name for name, is_dir in children if not is_dir}):
            folder_name = self.root.rstrip("/").rsplit("/", 1)[-1]
            return {assign_scene_ids([folder_name])[folder_name]: self.url}
        names = [
            name
            for name, is_dir in children
            if is_dir and _is_frame_folder({n for n, d in list_children(self.fs, f"{self.root}/{name}") if not d})
        ]
        return {scene_id: join_url(self.url, name) for name, scene_id in assign_scene_ids(names).items()}

    def scene_ids(self) -> list[str]:
        return sorted(self._scene_folders())

    def read(self, scene_id: str) -> SceneSample:
        """The frame of ``scene_id``: RGB, depth in metres, intrinsics; no ground truth."""
        check_scene_id(scene_id, self.url)
        folder_url = self._scene_folders().get(scene_id)
        if folder_url is None:
            raise self._unknown(scene_id)
        rgb_url = join_url(folder_url, RGB_FILE)
        depth_url = join_url(folder_url, DEPTH_FILE)
        camera_url = join_url(folder_url, CAMERA_FILE)
        K = read_matrix_text(camera_url, (3, 3))
        rgb = read_rgb(rgb_url, self.limits)
        depth_m = read_depth(depth_url, METRES_PER_DEPTH_UNIT, self.limits)
        frame = build_frame(
            scene_id, rgb, depth_m, K, rgb_url=rgb_url, depth_url=depth_url, camera_url=camera_url, source=folder_url,
            limits=self.limits,
        )
        return SceneSample(frame=frame, ground_truth=None, dataset=self.name)
