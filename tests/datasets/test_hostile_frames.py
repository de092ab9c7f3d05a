"""Every hostile frame of tests/support/hostile.py is refused at read time with one line that
names the file and the problem, without hanging and without decoding an oversized image."""

from __future__ import annotations

import time

import numpy as np
import pytest

from scenecomplete.datasets import open_dataset
from scenecomplete.datasets.io import read_file_bytes, read_rgb
from scenecomplete.datasets.limits import FrameLimits
from scenecomplete.errors import InputError, LimitExceeded
from tests.support.hostile import CASES, build_case, write_blank_png, write_frame


def read(folder, limits: FrameLimits | None = None):
    reader = open_dataset(str(folder), limits=limits)
    (scene_id,) = reader.scene_ids()
    return reader.read(scene_id)


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_hostile_frame_fails_naming_its_file(tmp_path, name):
    folder = build_case(tmp_path, name)
    started = time.perf_counter()
    with pytest.raises(InputError) as caught:
        read(folder)
    assert time.perf_counter() - started < 5.0  # a FIFO would block, a huge image take minutes
    expected_file = CASES[name][1]
    assert caught.value.source == str(folder / expected_file)
    assert "\n" not in str(caught.value) and caught.value.problem


def test_the_control_frame_reads(tmp_path):
    sample = read(write_frame(tmp_path / "good"))
    assert sample.frame.shape == (120, 160) and sample.frame.valid_depth.all()


@pytest.mark.parametrize(
    ("name", "override"),
    [("depth_in_metres", {"accept_depth_units": True}), ("depth_all_65535", {"accept_depth_units": True}),
     ("fx_0.001", {"accept_camera": True}), ("principal_point_outside", {"accept_camera": True})],
)
def test_an_override_accepts_an_implausible_frame(tmp_path, name, override):
    sample = read(build_case(tmp_path, name), FrameLimits(**override))
    assert sample.frame.shape == (120, 160)


def test_a_30000_pixel_square_png_is_cheap_to_build_and_refused_from_its_header(tmp_path):
    started = time.perf_counter()
    path = write_blank_png(tmp_path / "rgb.png", 30000, 30000)
    built = time.perf_counter() - started
    assert built < 5.0 and path.stat().st_size < 1_000_000
    started = time.perf_counter()
    with pytest.raises(LimitExceeded) as caught:
        read_rgb(str(path))
    assert time.perf_counter() - started < 1.0  # decoding it would allocate 2.7 GB
    assert "30000x30000" in caught.value.problem


def test_the_pixel_cap_is_a_setting(tmp_path):
    path = write_blank_png(tmp_path / "rgb.png", 64, 48)
    assert read_rgb(str(path), FrameLimits(max_pixels=64 * 48)).shape == (48, 64, 3)
    with pytest.raises(LimitExceeded):
        read_rgb(str(path), FrameLimits(max_pixels=64 * 48 - 1))


def test_a_jpeg_is_held_to_the_pixel_cap_from_its_header(tmp_path):
    # A JPEG's size comes from PIL's header parsing, not from the PNG fast path.
    import cv2

    path = tmp_path / "rgb.jpg"
    cv2.imwrite(str(path), np.zeros((48, 64, 3), np.uint8))
    assert read_rgb(str(path)).shape == (48, 64, 3)
    with pytest.raises(LimitExceeded):
        read_rgb(str(path), FrameLimits(max_pixels=100))


class TestFiles:
    def test_a_file_over_the_byte_cap_is_refused_before_reading(self, tmp_path):
        path = tmp_path / "cam_K.txt"
        path.write_bytes(b"1 " * 600)
        assert len(read_file_bytes(str(path), max_bytes=1200)) == 1200
        with pytest.raises(LimitExceeded) as caught:
            read_file_bytes(str(path), max_bytes=1000)
        assert "ingest.limits.max_file_bytes" in caught.value.problem

    def test_an_object_store_file_is_held_to_the_same_rules(self):
        import fsspec

        fs = fsspec.filesystem("memory")
        fs.pipe_file("/hostile/big.bin", b"x" * 2000)
        fs.makedirs("/hostile/folder.png", exist_ok=True)
        fs.pipe_file("/hostile/folder.png/inside", b"x")
        assert read_file_bytes("memory://hostile/big.bin", max_bytes=2000) == b"x" * 2000
        with pytest.raises(LimitExceeded):
            read_file_bytes("memory://hostile/big.bin", max_bytes=1999)
        with pytest.raises(InputError, match="is a directory"):
            read_file_bytes("memory://hostile/folder.png")
        with pytest.raises(InputError, match="does not exist"):
            read_file_bytes("memory://hostile/missing.png")


def test_a_reader_keeps_its_limits_when_it_travels_to_another_worker(tmp_path):
    import pickle

    limits = FrameLimits(accept_camera=True, max_pixels=123_456)
    reader = open_dataset(str(write_frame(tmp_path / "good")), limits=limits)
    assert pickle.loads(pickle.dumps(reader)).limits == limits


@pytest.mark.parametrize("fixture", ["upstream_folder", "graspnet_root", "bop_root"])
class TestEveryReader:
    """The limits bind every layout's reader, not only the upstream one."""

    def first(self, request, fixture, limits):
        reader = open_dataset(str(request.getfixturevalue(fixture)), limits=limits)
        return reader.read(reader.scene_ids()[0])

    def test_the_pixel_cap_refuses_the_colour_image(self, request, fixture):
        with pytest.raises(LimitExceeded) as caught:
            self.first(request, fixture, FrameLimits(max_pixels=100))
        assert "rgb" in caught.value.source and "max_pixels" in caught.value.problem

    def test_the_camera_bounds_apply_with_their_override(self, request, fixture):
        # The synthetic frame's fx / width is 60 / 64.
        with pytest.raises(InputError, match="focal length fx"):
            self.first(request, fixture, FrameLimits(min_focal_ratio=1.0, max_focal_ratio=2.0))
        self.first(request, fixture, FrameLimits(min_focal_ratio=1.0, max_focal_ratio=2.0, accept_camera=True))

    def test_the_depth_unit_bounds_apply_with_their_override(self, request, fixture):
        # Its depth lies between 0.547 and 0.8 m.
        with pytest.raises(InputError, match="depth is not in millimetres"):
            self.first(request, fixture, FrameLimits(min_depth_m=0.9, max_depth_m=30.0))
        self.first(request, fixture, FrameLimits(min_depth_m=0.9, max_depth_m=30.0, accept_depth_units=True))


def test_a_jpeg_header_past_pils_own_guard_is_over_the_cap(tmp_path):
    import struct

    # SOI, a baseline frame header claiming 60000x60000, a scan header, no image data.
    frame = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, 60000, 60000, 3) + b"\x01\x11\x00\x02\x11\x00\x03\x11\x00"
    scan = b"\xff\xda" + struct.pack(">HB", 12, 3) + b"\x01\x00\x02\x11\x03\x11\x00\x3f\x00"
    path = tmp_path / "rgb.jpg"
    path.write_bytes(b"\xff\xd8" + frame + scan + b"\x00" * 10 + b"\xff\xd9")
    with pytest.raises(LimitExceeded) as caught:
        read_rgb(str(path))
    assert caught.value.source == str(path) and "ingest.limits.max_pixels" in caught.value.problem
