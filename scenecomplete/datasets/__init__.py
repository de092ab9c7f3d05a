"""Dataset readers: each yields :class:`~scenecomplete.model.SceneSample` from one on-disk layout.

Readers are registered under the ``scenecomplete.readers`` entry-point group, so a new layout is
a plugin. :func:`open_dataset` picks the reader whose ``detect`` accepts the path.
"""

from scenecomplete.datasets.base import DatasetReader, available_readers, open_dataset

__all__ = ["DatasetReader", "available_readers", "open_dataset"]
