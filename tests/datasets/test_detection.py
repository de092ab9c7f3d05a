"""open_dataset: each layout is recognised by exactly one reader; anything else is an InputError."""

from __future__ import annotations

import pytest

from scenecomplete.datasets import available_readers, open_dataset
from scenecomplete.datasets.bop import BopReader
from scenecomplete.datasets.graspnet import GraspNetReader
from scenecomplete.datasets.upstream import UpstreamReader
from scenecomplete.errors import InputError

LAYOUTS = [
    ("upstream_folder", UpstreamReader),
    ("upstream_collection", UpstreamReader),
    ("graspnet_root", GraspNetReader),
    ("bop_root", BopReader),
]


class TestSmoke:
    def test_readers_are_registered(self):
        readers = available_readers()
        assert readers["upstream"] is UpstreamReader
        assert readers["graspnet"] is GraspNetReader
        assert readers["bop"] is BopReader

    @pytest.mark.parametrize(("fixture", "reader_class"), LAYOUTS)
    def test_exactly_one_reader_detects_each_layout(self, fixture, reader_class, request):
        url = str(request.getfixturevalue(fixture))
        detected = [name for name, reader in available_readers().items() if reader.detect(url)]
        assert detected == [reader_class.name]
        reader = open_dataset(url)
        assert type(reader) is reader_class
        assert reader.read(reader.scene_ids()[0]).frame.valid_depth.any()

    @pytest.mark.parametrize(("fixture", "reader_class"), LAYOUTS)
    def test_layout_by_name(self, fixture, reader_class, request):
        url = str(request.getfixturevalue(fixture))
        assert type(open_dataset(url, layout=reader_class.name)) is reader_class


class TestExceptions:
    def test_unknown_layout(self, tmp_path):
        (tmp_path / "photo.png").write_bytes(b"")
        with pytest.raises(InputError, match="unknown dataset layout"):
            open_dataset(str(tmp_path))

    def test_unknown_layout_name(self, bop_root):
        with pytest.raises(InputError, match="unknown dataset layout 'coco'"):
            open_dataset(str(bop_root), layout="coco")

    def test_missing_path(self, tmp_path):
        with pytest.raises(InputError, match="does not exist"):
            open_dataset(str(tmp_path / "nowhere"))


class TestCopies:
    @pytest.mark.parametrize(("fixture", "reader_class"), LAYOUTS)
    def test_reader_copies_by_its_arguments(self, fixture, reader_class, request):
        # A flow may hand a reader to another worker; it must not drag its lock along.
        import copy

        reader = open_dataset(str(request.getfixturevalue(fixture)))
        reader.scene_ids()  # fill the caches first
        clone = copy.deepcopy(reader)
        assert type(clone) is reader_class and clone.url == reader.url
        assert clone.scene_ids() == reader.scene_ids()
