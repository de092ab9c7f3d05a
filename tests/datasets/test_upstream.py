"""UpstreamReader: the upstream SceneComplete folder layout (rgb.png, depth.png in mm, cam_K.txt)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from scenecomplete.datasets import open_dataset
from scenecomplete.datasets.upstream import UpstreamReader, sanitise_scene_id
from scenecomplete.errors import InputError

# ------------------------------------------------------------------------------------ smoke


class TestSmoke:
    def test_one_folder_is_one_scene_named_after_it(self, upstream_folder):
        reader = UpstreamReader(str(upstream_folder))
        assert reader.scene_ids() == ["kitchen_01"]
        assert len(reader) == 1
        sample = reader.read("kitchen_01")
        assert sample.ground_truth is None
        assert sample.dataset == "upstream"
        assert sample.frame.scene_id == "kitchen_01"
        assert sample.frame.source == str(upstream_folder)

    def test_folder_of_folders_lists_frame_folders_only(self, upstream_collection):
        reader = UpstreamReader(str(upstream_collection))
        # 'notes' holds no frame file and hidden folders are skipped; odd names are sanitised.
        assert reader.scene_ids() == ["a", "b", "my_scene_1"]
        samples = list(reader)
        assert [s.frame.scene_id for s in samples] == ["a", "b", "my_scene_1"]
        assert samples[2].frame.source.endswith("my scene (1)")

    def test_listing_reads_no_image(self, upstream_collection, files):
        for image in upstream_collection.glob("*/*.png"):
            files.corrupt(image)
        assert UpstreamReader(str(upstream_collection)).scene_ids() == ["a", "b", "my_scene_1"]

    def test_fsspec_url(self, upstream_folder):
        reader = UpstreamReader(f"file://{upstream_folder}")
        assert reader.read("kitchen_01").frame.shape == (48, 64)

    @pytest.mark.parametrize("which", ["upstream_folder", "upstream_collection"])
    def test_open_dataset_detects_the_layout(self, which, request):
        path = request.getfixturevalue(which)
        assert UpstreamReader.detect(str(path))
        assert isinstance(open_dataset(str(path)), UpstreamReader)

    def test_detect_rejects_other_folders(self, tmp_path, bop_root, graspnet_root):
        (tmp_path / "empty").mkdir()
        for path in (tmp_path / "empty", bop_root, graspnet_root, tmp_path / "missing"):
            assert not UpstreamReader.detect(str(path))

    def test_detect_needs_all_three_files(self, upstream_folder):
        (upstream_folder / "cam_K.txt").unlink()
        assert not UpstreamReader.detect(str(upstream_folder))


# ------------------------------------------------------------------------------------ numbers


class TestNumbers:
    def test_depth_millimetres_become_metres(self, upstream_folder, frame):
        depth = UpstreamReader(str(upstream_folder)).read("kitchen_01").frame.depth
        assert depth.dtype == np.float32
        np.testing.assert_allclose(depth, frame.depth_m, atol=1e-6)
        assert depth[0, 0] == 0.0  # a hole stays a hole

    def test_rgb_and_intrinsics(self, upstream_folder, frame):
        loaded = UpstreamReader(str(upstream_folder)).read("kitchen_01").frame
        np.testing.assert_array_equal(loaded.rgb, frame.rgb)
        np.testing.assert_allclose(loaded.intrinsics.matrix, frame.K)
        assert (loaded.intrinsics.width, loaded.intrinsics.height) == (64, 48)

    @pytest.mark.parametrize(
        ("folder_name", "scene_id"),
        [("scene-3", "scene-3"), ("my scene (1)", "my_scene_1"), ("..hidden..x", "hidden.x"), ("é9", "9")],
    )
    def test_sanitise_scene_id(self, folder_name, scene_id):
        assert sanitise_scene_id(folder_name, "src") == scene_id


# ------------------------------------------------------------------------------------ exceptions


def _rewrite_depth_8bit(folder, files, frame):
    files.png(folder / "depth.png", (frame.depth_mm // 10).astype(np.uint8))


def _shrink_depth(folder, files, frame):
    files.png(folder / "depth.png", frame.depth_mm[:24, :32])


def _zero_depth(folder, files, frame):
    files.png(folder / "depth.png", np.zeros_like(frame.depth_mm))


def _zero_focal(folder, files, frame):
    K = frame.K.copy()
    K[0, 0] = 0.0
    np.savetxt(folder / "cam_K.txt", K)


def _negative_focal(folder, files, frame):
    K = frame.K.copy()
    K[1, 1] = -60.0
    np.savetxt(folder / "cam_K.txt", K)


def _short_matrix(folder, files, frame):
    (folder / "cam_K.txt").write_text("60 0 31.5\n0 62 23.5\n")


def _text_in_matrix(folder, files, frame):
    (folder / "cam_K.txt").write_text("fx 0 31.5 0 fy 23.5 0 0 1")


BREAKAGES = [
    # (id, how the frame is broken, file named in the error, words of the problem)
    ("missing rgb", lambda f, files, fr: (f / "rgb.png").unlink(), "rgb.png", "does not exist"),
    ("missing depth", lambda f, files, fr: (f / "depth.png").unlink(), "depth.png", "does not exist"),
    ("missing camera", lambda f, files, fr: (f / "cam_K.txt").unlink(), "cam_K.txt", "does not exist"),
    ("8-bit depth", _rewrite_depth_8bit, "depth.png", "16-bit"),
    ("size mismatch", _shrink_depth, "depth.png", "does not match"),
    ("all-zero depth", _zero_depth, "depth.png", "zero or NaN everywhere"),
    ("zero focal length", _zero_focal, "cam_K.txt", "focal length must be positive"),
    ("negative focal length", _negative_focal, "cam_K.txt", "focal length must be positive"),
    ("corrupt rgb", lambda f, files, fr: files.corrupt(f / "rgb.png"), "rgb.png", "not a readable image"),
    ("corrupt depth", lambda f, files, fr: files.corrupt(f / "depth.png"), "depth.png", "not a readable image"),
    ("matrix too short", _short_matrix, "cam_K.txt", "expected 9 numbers"),
    ("matrix not numbers", _text_in_matrix, "cam_K.txt", "numbers only"),
]


class TestExceptions:
    @pytest.mark.parametrize(
        ("break_frame", "named_file", "problem"),
        [pytest.param(*case[1:], id=case[0]) for case in BREAKAGES],
    )
    def test_bad_frame_names_file_and_problem(self, upstream_folder, files, frame, break_frame, named_file, problem):
        break_frame(upstream_folder, files, frame)
        reader = UpstreamReader(str(upstream_folder))
        assert reader.scene_ids() == ["kitchen_01"]  # listing still works: it reads nothing
        with pytest.raises(InputError) as caught:
            reader.read("kitchen_01")
        assert caught.value.source.endswith(named_file)
        assert problem in caught.value.problem

    @pytest.mark.parametrize("scene_id", ["../x", "a/b", "..", "a\\b", ""])
    def test_scene_id_with_path_parts(self, upstream_collection, scene_id):
        with pytest.raises(InputError, match="scene id"):
            UpstreamReader(str(upstream_collection)).read(scene_id)

    def test_unknown_scene_id(self, upstream_collection):
        with pytest.raises(InputError, match="no scene 'c'") as caught:
            UpstreamReader(str(upstream_collection)).read("c")
        assert caught.value.source == str(upstream_collection)

    def test_single_folder_name_that_cannot_be_an_id_is_named_by_a_digest(self, tmp_path, frame, write_upstream_folder):
        folder = write_upstream_folder(tmp_path / "---", frame)
        reader = UpstreamReader(str(folder))
        [scene_id] = reader.scene_ids()
        assert re.fullmatch(r"scene-[0-9a-f]{8}", scene_id)
        assert reader.read(scene_id).frame.source == str(folder)

    def test_a_subfolder_name_with_no_letter_to_keep_is_named_by_a_digest(self, upstream_collection, frame, write_upstream_folder):
        write_upstream_folder(upstream_collection / "(!)", frame)
        write_upstream_folder(upstream_collection / "日本語", frame)
        ids = UpstreamReader(str(upstream_collection)).scene_ids()
        digests = [i for i in ids if i.startswith("scene-")]
        assert len(digests) == 2 and ids == sorted(["a", "b", "my_scene_1", *digests])
        # The id depends on the name alone: the same folder gets it again, whatever else is listed.
        assert digests == [i for i in UpstreamReader(str(upstream_collection)).scene_ids() if i.startswith("scene-")]

    def test_colliding_sanitised_names_are_told_apart_by_a_digest(self, upstream_collection):
        import shutil

        shutil.copytree(upstream_collection / "my scene (1)", upstream_collection / "my_scene_1")
        reader = UpstreamReader(str(upstream_collection))
        ids = reader.scene_ids()
        # The folder already named like the id keeps it; the sanitised one gets a suffix.
        assert "my_scene_1" in ids and reader.read("my_scene_1").frame.source.endswith("/my_scene_1")
        [other] = [i for i in ids if i.startswith("my_scene_1-")]
        assert reader.read(other).frame.source.endswith("my scene (1)")

    @pytest.mark.parametrize(
        ("names", "expected"),
        [
            (["a b", "a_b"], {"a_b": "a_b"}),  # the exact name keeps its id
            (["a b", "a  b"], {}),  # neither is exact: both get a suffix
            (["é9", "9"], {"9": "9"}),
        ],
    )
    def test_assigned_ids_are_distinct_and_exact_names_keep_theirs(self, names, expected):
        from scenecomplete.datasets.upstream import assign_scene_ids
        from scenecomplete.validation import check_scene_id

        ids = assign_scene_ids(names)
        assert len(set(ids.values())) == len(names)
        assert all(check_scene_id(i, "test") == i for i in ids.values())
        assert {name: i for name, i in ids.items() if name == i} == expected

    def test_missing_dataset_path(self, tmp_path):
        with pytest.raises(InputError, match="does not exist"):
            UpstreamReader(str(tmp_path / "nowhere"))
