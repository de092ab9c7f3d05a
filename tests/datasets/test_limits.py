"""scenecomplete.datasets.limits: the caps and plausibility checks, each with its override."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from scenecomplete.datasets.limits import FrameLimits, check_camera, check_depth_units, check_pixels
from scenecomplete.errors import InputError, LimitExceeded
from scenecomplete.pipeline.config import load_pipeline_config


def K(fx=500.0, fy=500.0, cx=319.5, cy=239.5) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


DEFAULT = FrameLimits()


class TestPixels:
    def test_at_the_cap_passes_and_one_pixel_over_fails_naming_file_and_setting(self):
        limits = FrameLimits(max_pixels=640 * 480)
        check_pixels(640, 480, "rgb.png", limits)
        with pytest.raises(LimitExceeded) as caught:
            check_pixels(640, 481, "rgb.png", limits)
        assert caught.value.source == "rgb.png"
        assert "640x481" in caught.value.problem and "ingest.limits.max_pixels" in caught.value.problem

    def test_the_cap_may_not_exceed_pils_own_guard(self):
        with pytest.raises(ValidationError):
            FrameLimits(max_pixels=200_000_000)


class TestCamera:
    @pytest.mark.parametrize("camera", [K(), K(fx=615.0, fy=615.0), K(fx=64.0, fy=48.0), K(cx=-0.5, cy=479.5)])
    def test_real_cameras_pass(self, camera):
        check_camera(camera, 640, 480, "cam_K.txt", DEFAULT)

    @pytest.mark.parametrize(
        ("camera", "words"),
        [
            (K(fx=0.001), "fx = 0.001 px is implausible"),
            (K(fx=1e9), "fx = 1e+09 px is implausible"),
            (K(fy=10.0), "fy = 10 px is implausible"),
            (K(cx=960.0), "principal point cx = 960 px lies outside"),
            (K(cy=-3.0), "principal point cy = -3 px lies outside"),
        ],
    )
    def test_implausible_cameras_fail_with_the_value_and_the_override(self, camera, words):
        with pytest.raises(InputError) as caught:
            check_camera(camera, 640, 480, "cam_K.txt", DEFAULT)
        assert caught.value.source == "cam_K.txt"
        assert words in caught.value.problem
        assert "ingest.limits.accept_camera=true" in caught.value.problem

    def test_the_override_accepts_them(self):
        check_camera(K(fx=0.001, cx=960.0), 640, 480, "cam_K.txt", FrameLimits(accept_camera=True))

    def test_the_bounds_are_settings(self):
        check_camera(K(fx=40.0), 640, 480, "cam_K.txt", FrameLimits(min_focal_ratio=0.05))
        with pytest.raises(InputError):
            check_camera(K(), 640, 480, "cam_K.txt", FrameLimits(max_focal_ratio=0.5))


class TestDepthUnits:
    def test_a_tabletop_in_millimetres_passes(self):
        depth = np.full((4, 4), 0.8, np.float32)
        depth[0, 0] = 0.0
        check_depth_units(depth, "depth.png", DEFAULT)

    @pytest.mark.parametrize(
        ("value", "words"), [(0.001, "at most 1 mm"), (0.010, "at most 10 mm"), (65.535, "beyond 65.535 m")]
    )
    def test_depth_in_other_units_fails_with_the_override(self, value, words):
        depth = np.full((4, 4), value, np.float32)
        depth[1, 1] = 0.0  # holes do not count either way
        with pytest.raises(InputError) as caught:
            check_depth_units(depth, "depth.png", DEFAULT)
        assert caught.value.source == "depth.png"
        assert "depth is not in millimetres" in caught.value.problem and words in caught.value.problem
        assert "ingest.limits.accept_depth_units=true" in caught.value.problem
        check_depth_units(depth, "depth.png", FrameLimits(accept_depth_units=True))

    def test_one_plausible_pixel_is_enough(self):
        depth = np.full((4, 4), 0.002, np.float32)
        depth[2, 2] = 0.5
        check_depth_units(depth, "depth.png", DEFAULT)

    def test_no_valid_depth_is_left_to_the_caller(self):
        check_depth_units(np.zeros((4, 4), np.float32), "depth.png", DEFAULT)


class TestConfiguration:
    def test_limits_are_ingest_settings_a_user_overrides_by_name(self):
        config = load_pipeline_config(
            overrides={"ingest.limits.accept_depth_units": True, "ingest.limits.max_pixels": 1000}
        )
        assert config.ingest.limits.accept_depth_units and config.ingest.limits.max_pixels == 1000
        assert config.ingest.limits.accept_camera is False

    def test_crossed_bounds_are_a_config_error(self):
        with pytest.raises(ValidationError):
            FrameLimits(min_depth_m=30.0)
        with pytest.raises(ValidationError):
            FrameLimits(min_focal_ratio=40.0)
