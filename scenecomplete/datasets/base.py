"""The reader protocol and layout detection."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from importlib.metadata import entry_points
from typing import Any, ClassVar

from scenecomplete.datasets.limits import DEFAULT_LIMITS, FrameLimits
from scenecomplete.errors import InputError
from scenecomplete.model import SceneSample
from scenecomplete.storage.s3 import url_to_fs


class DatasetReader(ABC):
    """One dataset layout. A reader is cheap to build; it reads files only when asked.

    Args:
        url: the dataset's root (a local path or an fsspec URL).
    """

    name: ClassVar[str]
    """Registry name, e.g. ``"bop"``."""

    limits: FrameLimits = DEFAULT_LIMITS
    """Caps and plausibility bounds every frame read must meet (:func:`open_dataset` sets them)."""

    def __init__(self, url: str) -> None:
        self.url = str(url).rstrip("/")
        self.fs, self.root = url_to_fs(self.url)
        if not self.fs.exists(self.root):
            raise InputError(self.url, "dataset path does not exist")

    @classmethod
    @abstractmethod
    def detect(cls, url: str) -> bool:
        """Whether ``url`` looks like this layout (checks a few marker files, reads nothing big)."""

    @classmethod
    def near_miss(cls, url: str) -> InputError | None:
        """Where ``url`` is almost this layout, the error that says what is missing; else None."""
        return None

    @abstractmethod
    def scene_ids(self) -> list[str]:
        """Every frame's scene id, sorted; ids are safe storage-key components."""

    @abstractmethod
    def read(self, scene_id: str) -> SceneSample:
        """One frame with its ground truth where the layout has it."""

    def __iter__(self) -> Iterator[SceneSample]:
        for scene_id in self.scene_ids():
            yield self.read(scene_id)

    def __len__(self) -> int:
        return len(self.scene_ids())

    def _unknown(self, scene_id: str) -> InputError:
        return InputError(self.url, f"no scene {scene_id!r} in this {self.name} dataset")


def available_readers() -> dict[str, type[DatasetReader]]:
    """Reader classes registered as ``scenecomplete.readers`` entry points, by name."""
    readers: dict[str, type[DatasetReader]] = {}
    for entry in entry_points(group="scenecomplete.readers"):
        readers[entry.name] = entry.load()
    return readers


def open_dataset(
    url: str, layout: str | None = None, *, limits: FrameLimits | None = None, **options: Any
) -> DatasetReader:
    """Open ``url`` with the named reader, or the one that recognises its layout.

    ``limits`` bound every frame the reader reads (default: :class:`FrameLimits`'s defaults;
    a pipeline passes ``config.ingest.limits``). ``options`` go to the reader (e.g.
    ``camera="kinect"`` for GraspNet-1B, ``splits=["test"]`` for BOP).
    """
    reader = _open_reader(url, layout, **options)
    if limits is not None:
        reader.limits = limits
    return reader


def _open_reader(url: str, layout: str | None, **options: Any) -> DatasetReader:
    fs, root = url_to_fs(str(url))
    if not fs.exists(root):
        raise InputError(url, "path does not exist")
    readers = available_readers()
    if layout is not None:
        if layout not in readers:
            raise InputError(url, f"unknown dataset layout {layout!r} (known: {', '.join(sorted(readers))})")
        return readers[layout](url, **options)
    matches = [name for name, reader in sorted(readers.items()) if reader.detect(str(url))]
    if not matches:
        for reader in readers.values():
            missing = reader.near_miss(str(url))
            if missing is not None:
                raise missing
        raise InputError(
            url,
            "unknown dataset layout: expected an upstream SceneComplete folder (rgb.png, depth.png, "
            "cam_K.txt), a GraspNet-1B root (scenes/scene_XXXX/...) or a BOP dataset "
            "(<split>/<scene>/scene_camera.json)",
        )
    if len(matches) > 1:
        raise InputError(url, f"ambiguous dataset layout: looks like {' and '.join(matches)}; pass the layout explicitly")
    return readers[matches[0]](url, **options)
