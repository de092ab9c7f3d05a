"""The shared reading helpers of scenecomplete.datasets.io that the readers build on."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scenecomplete.datasets.io import build_frame, join_url, list_children, make_pose, write_bytes_atomic
from scenecomplete.errors import InputError

K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])


def _frame(depth, rgb=None, K=K):
    rgb = np.zeros((*depth.shape, 3), np.uint8) if rgb is None else rgb
    return build_frame("s1", rgb, depth, K, rgb_url="r.png", depth_url="d.png", camera_url="k.txt", source="scene")


# ------------------------------------------------------------------------------------ smoke


class TestSmoke:
    def test_join_url(self):
        assert join_url("s3://bucket/root/", "a", "/b/") == "s3://bucket/root/a/b"
        assert join_url("/data", "x.png") == "/data/x.png"

    def test_list_children_skips_hidden_and_tolerates_missing(self, tmp_path):
        (tmp_path / "b").mkdir()
        (tmp_path / "a.txt").write_text("x")
        (tmp_path / ".hidden").write_text("x")
        import fsspec

        fs = fsspec.filesystem("file")
        assert list_children(fs, str(tmp_path)) == [("a.txt", False), ("b", True)]
        assert list_children(fs, str(tmp_path / "missing")) == []

    @pytest.mark.parametrize("scheme", ["local", "memory"])
    def test_write_bytes_atomic(self, tmp_path, scheme):
        import fsspec

        url = str(tmp_path / "deep" / "f.json") if scheme == "local" else "memory://atomic-test/deep/f.json"
        write_bytes_atomic(url, b"one")
        write_bytes_atomic(url, b"two")
        with fsspec.open(url, "rb") as handle:
            assert handle.read() == b"two"
        if scheme == "local":
            assert [p.name for p in (tmp_path / "deep").iterdir()] == ["f.json"]
        else:
            fsspec.filesystem("memory").rm("/atomic-test", recursive=True)

    def test_build_frame(self):
        frame = _frame(np.full((48, 64), 0.5, np.float32))
        assert frame.source == "scene" and frame.intrinsics.shape == (48, 64)


# ------------------------------------------------------------------------------------ numbers


class TestNumbers:
    def test_make_pose_snaps_rounded_rotations(self):
        rotation = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
        pose = make_pose(np.round(rotation, 5).reshape(-1), [1.0, 2.0, 3.0], "f", "object 0")
        np.testing.assert_allclose(pose.rotation, rotation, atol=1e-5)
        np.testing.assert_allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-12)
        np.testing.assert_array_equal(pose.translation, [1.0, 2.0, 3.0])


# ------------------------------------------------------------------------------------ exceptions


class TestExceptions:
    @pytest.mark.parametrize(
        ("rotation", "translation", "problem"),
        [
            (np.eye(3) * 1.1, [0, 0, 0], "not orthonormal"),
            (np.diag([1.0, 1.0, -1.0]), [0, 0, 0], "reflection"),
            (np.eye(3), [0, 0], "3 translation values"),
            (np.eye(3), [0, 0, np.nan], "NaN"),
            (["a"] * 9, [0, 0, 0], "not numbers"),
        ],
    )
    def test_make_pose_rejects(self, rotation, translation, problem):
        with pytest.raises(InputError, match=problem) as caught:
            make_pose(rotation, translation, "gt.json", "object 2")
        assert caught.value.source == "gt.json" and "object 2" in caught.value.problem

    @pytest.mark.parametrize("fill", [0.0, np.nan])
    def test_depth_zero_or_nan_everywhere(self, fill):
        with pytest.raises(InputError, match="zero or NaN everywhere") as caught:
            _frame(np.full((4, 6), fill, np.float32))
        assert caught.value.source == "d.png"

    def test_size_mismatch_names_depth(self):
        with pytest.raises(InputError, match="does not match r.png") as caught:
            _frame(np.ones((4, 6), np.float32), rgb=np.zeros((4, 5, 3), np.uint8))
        assert caught.value.source == "d.png"

    def test_bad_intrinsics_name_camera_file(self):
        with pytest.raises(InputError, match="invalid camera intrinsics") as caught:
            _frame(np.ones((4, 6), np.float32), K=np.diag([-1.0, 1.0, 1.0]))
        assert caught.value.source == "k.txt"
