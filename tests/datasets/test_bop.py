"""BopReader (BOP / YCB-Video) and the BOP writer the benchmark generator uses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scenecomplete.datasets import open_dataset
from scenecomplete.datasets.bop import (
    BopObjectRecord,
    BopReader,
    encode_bop_depth,
    write_bop_frame,
    write_bop_models,
)
from scenecomplete.datasets.meshes import object_mesh
from scenecomplete.errors import InputError
from scenecomplete.model import CameraIntrinsics, Pose

FRAME_ID = "test-000002-000003"
SCENE = ("test", "000002")


def _scene_dir(root):
    return root.joinpath(*SCENE)


# ------------------------------------------------------------------------------------ reader: smoke


class TestReaderSmoke:
    def test_scene_ids_cover_every_split(self, bop_root):
        assert BopReader(str(bop_root)).scene_ids() == [
            "test-000002-000000",
            "test-000002-000003",
            "train_pbr-000000-000000",
        ]

    @pytest.mark.parametrize(
        ("splits", "expected"),
        [("test", ["test-000002-000000", "test-000002-000003"]), (["train_pbr"], ["train_pbr-000000-000000"])],
    )
    def test_split_option(self, bop_root, splits, expected):
        assert BopReader(str(bop_root), splits=splits).scene_ids() == expected

    def test_read_gives_frame_and_ground_truth(self, bop_root):
        sample = BopReader(str(bop_root)).read(FRAME_ID)
        assert sample.dataset == "bop"
        assert sample.frame.scene_id == FRAME_ID
        objects = sample.ground_truth.objects
        assert [o.object_id for o in objects] == [1, 6]
        assert [o.instance_id for o in objects] == [0, 1]
        assert [o.name for o in objects] == ["cracker_box", "obj_000006"]  # name from models_info.json
        assert objects[1].mesh_source.endswith("models/obj_000006.ply")
        assert all(o.mesh_unit_scale == 0.001 for o in objects)

    def test_jpeg_split_without_masks_or_info(self, bop_root):
        sample = BopReader(str(bop_root)).read("train_pbr-000000-000000")
        assert sample.frame.shape == (48, 64)
        for obj in sample.ground_truth.objects:
            assert obj.visible_mask is None and obj.amodal_mask is None and obj.visible_fraction is None

    def test_scene_without_scene_gt_has_no_ground_truth(self, bop_root):
        (bop_root / "train_pbr" / "000000" / "scene_gt.json").unlink()
        assert BopReader(str(bop_root)).read("train_pbr-000000-000000").ground_truth is None

    def test_without_models_info_names_follow_the_files(self, bop_root):
        (bop_root / "models" / "models_info.json").unlink()
        objects = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects
        assert [o.name for o in objects] == ["obj_000001", "obj_000006"]

    def test_iterating_reads_every_frame(self, bop_root):
        reader = BopReader(str(bop_root))
        assert [s.frame.scene_id for s in reader] == reader.scene_ids()

    def test_listing_reads_no_file(self, bop_root, files):
        for path in bop_root.rglob("*"):
            if path.is_file():
                files.corrupt(path)
        assert len(BopReader(str(bop_root)).scene_ids()) == 3

    def test_memory_filesystem(self, bop_root):
        import fsspec

        memory = fsspec.filesystem("memory")
        for path in bop_root.rglob("*"):
            if path.is_file():
                memory.pipe_file(f"/bop-copy/{path.relative_to(bop_root)}", path.read_bytes())
        try:
            reader = open_dataset("memory://bop-copy")
            assert isinstance(reader, BopReader)
            assert object_mesh(reader.read(FRAME_ID).ground_truth.objects[0]).is_watertight
        finally:
            memory.rm("/bop-copy", recursive=True)

    def test_open_dataset_detects_the_layout(self, bop_root):
        assert BopReader.detect(str(bop_root))
        assert isinstance(open_dataset(str(bop_root)), BopReader)

    def test_detect_rejects_other_folders(self, tmp_path, graspnet_root, upstream_collection):
        for path in (graspnet_root, upstream_collection, tmp_path / "missing"):
            assert not BopReader.detect(str(path))


# ------------------------------------------------------------------------------------ reader: numbers


class TestReaderNumbers:
    def test_depth_scale_gives_metres(self, bop_root, frame):
        # test/ stores 0.1 mm units with depth_scale 0.1; train_pbr/ stores mm with 1.0.
        reader = BopReader(str(bop_root))
        for scene_id in (FRAME_ID, "train_pbr-000000-000000"):
            np.testing.assert_allclose(reader.read(scene_id).frame.depth, frame.depth_m, atol=1e-6)

    def test_poses_translation_in_metres(self, bop_root, frame):
        objects = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects
        for loaded, expected in zip(objects, frame.objects, strict=True):
            np.testing.assert_allclose(loaded.pose.as_matrix(), expected.pose_matrix, atol=1e-9)

    def test_intrinsics_rgb_and_masks(self, bop_root, frame):
        sample = BopReader(str(bop_root)).read(FRAME_ID)
        np.testing.assert_allclose(sample.frame.intrinsics.matrix, frame.K)
        np.testing.assert_array_equal(sample.frame.rgb, frame.rgb)
        for loaded, expected in zip(sample.ground_truth.objects, frame.objects, strict=True):
            np.testing.assert_array_equal(loaded.amodal_mask, expected.amodal)
            np.testing.assert_array_equal(loaded.visible_mask, expected.visible)

    def test_no_table_plane_in_plain_bop(self, bop_root):
        assert BopReader(str(bop_root)).read(FRAME_ID).ground_truth.table_plane is None

    def test_visible_fraction_from_info_file(self, bop_root):
        objects = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects
        assert [o.visible_fraction for o in objects] == [0.5, 0.5]

    @pytest.mark.parametrize("info_file", ["absent", "without visib_fract"])
    def test_visible_fraction_from_masks_without_info(self, bop_root, frame, files, info_file):
        path = _scene_dir(bop_root) / "scene_gt_info.json"
        if info_file == "absent":
            path.unlink()
        else:
            files.json(path, {"3": [{"px_count_all": 1}, {}]})
        objects = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects
        for loaded, expected in zip(objects, frame.objects, strict=True):
            assert loaded.visible_fraction == pytest.approx(expected.visible.sum() / expected.amodal.sum())
        assert objects[0].visible_fraction < 1.0 and objects[1].visible_fraction == 1.0

    def test_mesh_loads_in_metres(self, bop_root, frame):
        obj = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects[0]
        np.testing.assert_allclose(object_mesh(obj).extents, frame.objects[0].size_m, atol=1e-9)

    def test_nearly_orthonormal_rotation_is_accepted(self, bop_root, files, frame):
        # BOP files store rotations with a few decimals; that rounding is no error.
        gt = json.loads((_scene_dir(bop_root) / "scene_gt.json").read_text())
        gt["3"][0]["cam_R_m2c"] = [round(v, 4) for v in gt["3"][0]["cam_R_m2c"]]
        files.json(_scene_dir(bop_root) / "scene_gt.json", gt)
        pose = BopReader(str(bop_root)).read(FRAME_ID).ground_truth.objects[0].pose
        np.testing.assert_allclose(pose.rotation, frame.objects[0].rotation, atol=1e-3)


# ------------------------------------------------------------------------------------ reader: exceptions


def _edit_json(name, edit):
    """A breakage that loads one of the scene's JSON files, edits it in place and writes it."""

    def apply(root, files, frame):
        path = _scene_dir(root) / name if not name.startswith("models") else root / name
        document = json.loads(path.read_text())
        edit(document)
        files.json(path, document)

    return apply


def _camera_value(key, value):
    return _edit_json("scene_camera.json", lambda d: d["3"].__setitem__(key, value))


def _gt_value(key, value):
    return _edit_json("scene_gt.json", lambda d: d["3"][0].__setitem__(key, value))


def _focal(index, value):
    def edit(document):
        document["3"]["cam_K"][index] = value

    return _edit_json("scene_camera.json", edit)


def _png(relative, make):
    def write(root, files, frame):
        files.png(_scene_dir(root).joinpath(*relative.split("/")), make(frame))

    return write


def _remove(relative):
    def remove(root, files, frame):
        (root / relative if relative.startswith("models") else _scene_dir(root) / relative).unlink()

    return remove


def _corrupt(relative):
    def corrupt(root, files, frame):
        files.corrupt(root / relative if relative.startswith("models") else _scene_dir(root) / relative)

    return corrupt


def _half_json(relative):
    def truncate(root, files, frame):
        path = root / relative if relative.startswith("models") else _scene_dir(root) / relative
        path.write_text(path.read_text()[: len(path.read_text()) // 2])

    return truncate


BREAKAGES = [
    ("missing depth", _remove("depth/000003.png"), "depth/000003.png", "does not exist"),
    ("missing scene_camera", _remove("scene_camera.json"), "scene_camera.json", "does not exist"),
    ("missing model", _remove("models/obj_000006.ply"), "models/obj_000006.ply", "does not exist"),
    ("missing amodal mask", _remove("mask/000003_000001.png"), "mask/000003_000001.png", "does not exist"),
    ("missing visible mask", _remove("mask_visib/000003_000000.png"), "mask_visib/000003_000000.png", "does not exist"),
    ("8-bit depth", _png("depth/000003.png", lambda f: (f.depth_mm // 10).astype(np.uint8)), "depth/000003.png", "16-bit"),
    ("depth size mismatch", _png("depth/000003.png", lambda f: f.depth_mm[:, :32]), "depth/000003.png", "does not match"),
    ("mask size mismatch", _png("mask/000003_000000.png", lambda f: np.zeros((8, 8), np.uint8)), "mask/000003_000000.png", "does not match"),
    ("all-zero depth", _png("depth/000003.png", lambda f: np.zeros_like(f.depth_mm)), "depth/000003.png", "zero or NaN"),
    ("zero focal length", _focal(0, 0.0), "scene_camera.json", "focal lengths must be positive"),
    ("negative focal length", _focal(4, -62.0), "scene_camera.json", "focal lengths must be positive"),
    ("corrupt rgb", _corrupt("rgb/000003.png"), "rgb/000003.png", "not a readable image"),
    ("corrupt depth", _corrupt("depth/000003.png"), "depth/000003.png", "not a readable image"),
    ("corrupt mask", _corrupt("mask_visib/000003_000001.png"), "mask_visib/000003_000001.png", "not a readable image"),
    ("malformed scene_camera", _half_json("scene_camera.json"), "scene_camera.json", "not valid JSON"),
    ("malformed scene_gt", _half_json("scene_gt.json"), "scene_gt.json", "not valid JSON"),
    ("malformed scene_gt_info", _half_json("scene_gt_info.json"), "scene_gt_info.json", "not valid JSON"),
    ("malformed models_info", _half_json("models/models_info.json"), "models_info.json", "not valid JSON"),
    ("empty scene_camera", _edit_json("scene_camera.json", lambda d: d.clear()), "scene_camera.json", "no entry for image 3"),
    (
        "scene_camera is a list",
        lambda root, files, frame: files.json(_scene_dir(root) / "scene_camera.json", []),
        "scene_camera.json",
        "expected a JSON object",
    ),
    ("no camera entry", _edit_json("scene_camera.json", lambda d: d.pop("3")), "scene_camera.json", "no entry for image 3"),
    ("no gt entry", _edit_json("scene_gt.json", lambda d: d.pop("3")), "scene_gt.json", "no entry for image 3"),
    ("no cam_K", _edit_json("scene_camera.json", lambda d: d["3"].pop("cam_K")), "scene_camera.json", "missing 'cam_K'"),
    ("no depth_scale", _edit_json("scene_camera.json", lambda d: d["3"].pop("depth_scale")), "scene_camera.json", "missing 'depth_scale'"),
    ("cam_K too short", _camera_value("cam_K", [60.0, 0.0, 31.5]), "scene_camera.json", "list of 9 numbers"),
    ("zero depth_scale", _camera_value("depth_scale", 0), "scene_camera.json", "depth_scale must be a positive"),
    ("text depth_scale", _camera_value("depth_scale", "0.1"), "scene_camera.json", "depth_scale must be a positive"),
    ("no obj_id", _edit_json("scene_gt.json", lambda d: d["3"][0].pop("obj_id")), "scene_gt.json", "missing 'obj_id'"),
    ("obj_id not an integer", _gt_value("obj_id", "one"), "scene_gt.json", "obj_id must be"),
    ("rotation not orthonormal", _gt_value("cam_R_m2c", [1, 0, 0, 0, 2, 0, 0, 0, 1]), "scene_gt.json", "invalid pose"),
    ("rotation is a reflection", _gt_value("cam_R_m2c", [1, 0, 0, 0, 1, 0, 0, 0, -1]), "scene_gt.json", "reflection"),
    ("translation too short", _gt_value("cam_t_m2c", [1.0, 2.0]), "scene_gt.json", "list of 3 numbers"),
    ("gt entry not a list", _edit_json("scene_gt.json", lambda d: d.__setitem__("3", {"obj_id": 1})), "scene_gt.json", "expected a list"),
    ("info shorter than gt", _edit_json("scene_gt_info.json", lambda d: d["3"].pop()), "scene_gt_info.json", "expected a list of 2"),
    ("table_plane too short", _camera_value("table_plane", [0.0, 0.0, -1.0]), "scene_camera.json", "list of 4 numbers"),
    ("table_plane without normal", _camera_value("table_plane", [0.0, 0.0, 0.0, 800.0]), "scene_camera.json", "normal is zero"),
    ("visib_fract out of range", _edit_json("scene_gt_info.json", lambda d: d["3"][0].__setitem__("visib_fract", 2)), "scene_gt_info.json", "in [0, 1]"),
]


class TestReaderExceptions:
    @pytest.mark.parametrize(
        ("break_frame", "named_file", "problem"),
        [pytest.param(*case[1:], id=case[0]) for case in BREAKAGES],
    )
    def test_bad_frame_names_file_and_problem(self, bop_root, files, frame, break_frame, named_file, problem):
        break_frame(bop_root, files, frame)
        # The split is named: without scene_camera.json its only scene no longer looks like one.
        reader = BopReader(str(bop_root), splits="test")
        assert FRAME_ID in reader.scene_ids()
        with pytest.raises(InputError) as caught:
            reader.read(FRAME_ID)
        assert caught.value.source.endswith(named_file)
        assert problem in caught.value.problem

    def test_other_frames_still_read_when_one_is_bad(self, bop_root, files):
        files.corrupt(_scene_dir(bop_root) / "depth" / "000003.png")
        reader = BopReader(str(bop_root))
        assert reader.read("test-000002-000000").frame.scene_id == "test-000002-000000"

    @pytest.mark.parametrize("scene_id", ["../x", "test/000002/000003", "test-000002-..", ""])
    def test_scene_id_with_path_parts(self, bop_root, scene_id):
        with pytest.raises(InputError, match="scene id"):
            BopReader(str(bop_root)).read(scene_id)

    @pytest.mark.parametrize(
        "scene_id",
        [
            "test-000002-000001",  # no such image
            "test-000009-000000",  # no such scene
            "val-000002-000003",  # no such split
            "models-000002-000003",  # a folder, but not a split
            "test-2-3",  # ids are zero-padded
            "test-000002",
        ],
    )
    def test_unknown_scene_id(self, bop_root, scene_id):
        with pytest.raises(InputError, match="no scene") as caught:
            BopReader(str(bop_root)).read(scene_id)
        assert caught.value.source == str(bop_root)

    def test_split_outside_the_option_is_unknown(self, bop_root):
        with pytest.raises(InputError, match="no scene"):
            BopReader(str(bop_root), splits="train_pbr").read(FRAME_ID)

    def test_oddly_named_split_folders_get_ids_and_cost_no_other_split(self, bop_root):
        import shutil

        for odd in ("test (copy)", "日本語"):
            shutil.copytree(bop_root / "test", bop_root / odd)
        reader = BopReader(str(bop_root))
        ids = reader.scene_ids()
        assert {"test-000002-000003", "train_pbr-000000-000000", "test_copy-000002-000003"} <= set(ids)
        [digest] = {i.rsplit("-", 2)[0] for i in ids} - {"test", "train_pbr", "test_copy"}
        assert digest.startswith("scene-")
        for split in ("test_copy", digest):
            sample = reader.read(f"{split}-000002-000003")
            assert sample.frame.depth.tolist() == reader.read(FRAME_ID).frame.depth.tolist()
        assert reader.read(f"{digest}-000002-000003").frame.source.endswith("日本語/000002/rgb/000003.png")

    def test_requested_split_that_is_missing(self, bop_root):
        with pytest.raises(InputError, match="split folder does not exist") as caught:
            BopReader(str(bop_root), splits=["test", "val"]).scene_ids()
        assert caught.value.source.endswith("val")

    @pytest.mark.parametrize("split", ["../test", "a/b"])
    def test_split_option_with_path_parts(self, bop_root, split):
        with pytest.raises(InputError, match="scene id"):
            BopReader(str(bop_root), splits=split)

    def test_missing_dataset_path(self, tmp_path):
        with pytest.raises(InputError, match="does not exist"):
            BopReader(str(tmp_path / "nowhere"))


# ------------------------------------------------------------------------------------ writer


def _records(frame):
    return [
        BopObjectRecord(
            obj_id=obj.obj_id,
            pose=Pose.from_matrix(obj.pose_matrix),
            visible_mask=obj.visible,
            amodal_mask=obj.amodal,
        )
        for obj in frame.objects
    ]


def _write_dataset(root, frame, files, depth_scale=0.1):
    write_bop_models(
        str(root),
        {obj.obj_id: files.box_mesh(obj.size_m) for obj in frame.objects},
        names={1: "cracker_box"},
    )
    intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
    # Render noise: depth is continuous in metres, not whole millimetres.
    depth_m = frame.depth_m + np.where(frame.depth_mm > 0, 0.00037, 0.0)
    for im_id in (0, 1):
        write_bop_frame(str(root), "test", 5, im_id, frame.rgb, depth_m, intrinsics, _records(frame), depth_scale)
    return depth_m


class TestWriterSmoke:
    def test_files_written(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        scene = tmp_path / "test" / "000005"
        assert sorted(p.name for p in (tmp_path / "models").iterdir()) == [
            "models_info.json",
            "obj_000001.ply",
            "obj_000006.ply",
        ]
        for folder in ("rgb", "depth"):
            assert sorted(p.name for p in (scene / folder).iterdir()) == ["000000.png", "000001.png"]
        for folder in ("mask", "mask_visib"):
            assert sorted(p.name for p in (scene / folder).iterdir()) == [
                "000000_000000.png",
                "000000_000001.png",
                "000001_000000.png",
                "000001_000001.png",
            ]
        for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
            assert sorted(json.loads((scene / name).read_text())) == ["0", "1"]
        assert not list(tmp_path.rglob(".*"))  # no temporary file left behind

    def test_detected_and_read_by_the_reader(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        reader = open_dataset(str(tmp_path))
        assert isinstance(reader, BopReader)
        assert reader.scene_ids() == ["test-000005-000000", "test-000005-000001"]

    def test_rewriting_a_frame_replaces_its_entries(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
        write_bop_frame(str(tmp_path), "test", 5, 1, frame.rgb, frame.depth_m, intrinsics, _records(frame)[:1])
        scene = tmp_path / "test" / "000005"
        gt = json.loads((scene / "scene_gt.json").read_text())
        assert [len(gt["0"]), len(gt["1"])] == [2, 1]
        assert not (scene / "mask" / "000001_000001.png").exists()  # the stale mask went with it
        assert len(BopReader(str(tmp_path)).read("test-000005-000001").ground_truth.objects) == 1

    def test_frames_sorted_numerically_in_json(self, tmp_path, frame, files):
        intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
        for im_id in (10, 2):
            write_bop_frame(str(tmp_path), "test", 0, im_id, frame.rgb, frame.depth_m, intrinsics, [])
        assert list(json.loads((tmp_path / "test" / "000000" / "scene_camera.json").read_text())) == ["2", "10"]

    def test_memory_filesystem(self, frame, files):
        import fsspec

        try:
            _write_dataset("memory://bop-written", frame, files)
            assert BopReader("memory://bop-written").read("test-000005-000001").frame.shape == (48, 64)
        finally:
            fsspec.filesystem("memory").rm("/bop-written", recursive=True)


class TestWriterNumbers:
    def test_round_trip(self, tmp_path, frame, files):
        depth_m = _write_dataset(tmp_path, frame, files)
        sample = BopReader(str(tmp_path)).read("test-000005-000001")
        # Depth is quantised to depth_scale = 0.1 mm: at most half a step off.
        np.testing.assert_allclose(sample.frame.depth, depth_m, atol=0.05e-3 + 1e-7)
        assert np.array_equal(sample.frame.depth == 0, frame.depth_mm == 0)
        np.testing.assert_allclose(sample.frame.intrinsics.matrix, frame.K)
        np.testing.assert_array_equal(sample.frame.rgb, frame.rgb)
        for loaded, expected in zip(sample.ground_truth.objects, frame.objects, strict=True):
            assert loaded.object_id == expected.obj_id
            np.testing.assert_allclose(loaded.pose.as_matrix(), expected.pose_matrix, atol=1e-12)
            np.testing.assert_array_equal(loaded.visible_mask, expected.visible)
            np.testing.assert_array_equal(loaded.amodal_mask, expected.amodal)
            assert loaded.visible_fraction == pytest.approx(expected.visible.sum() / expected.amodal.sum())
            np.testing.assert_allclose(object_mesh(loaded).extents, expected.size_m, atol=1e-9)
        assert [o.name for o in sample.ground_truth.objects] == ["cracker_box", "obj_000006"]

    def test_table_plane_round_trip(self, tmp_path, frame, files):
        intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
        plane = np.array([0.0, -0.6, -0.8, 0.64]) * 2.0  # not unit length: the writer normalises
        write_bop_frame(str(tmp_path), "test", 0, 0, frame.rgb, frame.depth_m, intrinsics, _records(frame), table_plane=plane)
        write_bop_models(str(tmp_path), {obj.obj_id: files.box_mesh(obj.size_m) for obj in frame.objects})
        entry = json.loads((tmp_path / "test" / "000000" / "scene_camera.json").read_text())["0"]
        np.testing.assert_allclose(entry["table_plane"], [0.0, -0.6, -0.8, 640.0])  # d in mm
        loaded = BopReader(str(tmp_path)).read("test-000000-000000").ground_truth.table_plane
        np.testing.assert_allclose(loaded, [0.0, -0.6, -0.8, 0.64], atol=1e-12)

    def test_models_info_in_millimetres(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        info = json.loads((tmp_path / "models" / "models_info.json").read_text())
        size = np.array(frame.objects[0].size_m) * 1000.0
        entry = info["1"]
        assert entry["name"] == "cracker_box" and "name" not in info["6"]
        np.testing.assert_allclose([entry["size_x"], entry["size_y"], entry["size_z"]], size)
        np.testing.assert_allclose([entry["min_x"], entry["min_y"], entry["min_z"]], -size / 2)
        assert entry["diameter"] == pytest.approx(np.linalg.norm(size))

    def test_models_info_keeps_other_objects(self, tmp_path, frame, files):
        write_bop_models(str(tmp_path), {1: files.box_mesh((0.1, 0.1, 0.1))})
        write_bop_models(str(tmp_path), {2: files.box_mesh((0.2, 0.1, 0.1))}, names={2: "mug"})
        info = json.loads((tmp_path / "models" / "models_info.json").read_text())
        assert sorted(info) == ["1", "2"] and info["2"]["name"] == "mug"

    def test_scene_gt_info(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        info = json.loads((tmp_path / "test" / "000005" / "scene_gt_info.json").read_text())["0"]
        back = info[0]
        assert back["px_count_all"] == 22 * 24
        assert back["px_count_visib"] == int(frame.objects[0].visible.sum())
        assert back["px_count_valid"] == 22 * 24  # no holes inside its silhouette
        assert back["visib_fract"] == pytest.approx(back["px_count_visib"] / back["px_count_all"])
        assert back["bbox_obj"] == [6, 8, 23, 21]  # bop_toolkit: w = x_max - x_min
        front = info[1]
        assert front["visib_fract"] == 1.0 and front["bbox_visib"] == front["bbox_obj"] == [22, 20, 29, 21]

    def test_gt_in_millimetres(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        gt = json.loads((tmp_path / "test" / "000005" / "scene_gt.json").read_text())["0"][0]
        np.testing.assert_allclose(gt["cam_t_m2c"], frame.objects[0].translation_m * 1000.0)
        np.testing.assert_allclose(np.reshape(gt["cam_R_m2c"], (3, 3)), frame.objects[0].rotation)

    def test_encode_depth(self):
        depth_m = np.array([[0.0, np.nan, -0.0, 0.00004], [0.5, 0.50006, 7.0, np.inf]])
        units = encode_bop_depth(depth_m, 0.1)
        assert units.dtype == np.uint16
        assert units.tolist() == [[0, 0, 0, 0], [5000, 5001, 65535, 0]]


class TestWriterExceptions:
    @pytest.mark.parametrize(
        ("change", "message"),
        [
            ({"rgb": np.zeros((48, 64, 3), np.float32)}, "uint8"),
            ({"depth_m": np.ones((24, 64))}, "does not match"),
            ({"depth_m": -np.ones((48, 64))}, "negative"),
            ({"intrinsics": CameraIntrinsics(fx=1, fy=1, cx=1, cy=1, width=32, height=48)}, "intrinsics"),
            ({"depth_scale": 0.0}, "depth_scale"),
            ({"im_id": -1}, "im_id"),
            ({"scene": 1_000_000}, "scene"),
            ({"split": "../up"}, "scene id"),
            ({"table_plane": [0.0, 0.0, 0.0, 1.0]}, "table_plane"),
            ({"table_plane": [0.0, 1.0, np.nan, 1.0]}, "table_plane"),
        ],
    )
    def test_bad_arguments(self, tmp_path, frame, change, message):
        arguments = dict(
            root=str(tmp_path),
            split="test",
            scene=0,
            im_id=0,
            rgb=frame.rgb,
            depth_m=frame.depth_m,
            intrinsics=CameraIntrinsics.from_matrix(frame.K, width=64, height=48),
            objects=_records(frame),
        )
        arguments.update(change)
        with pytest.raises(ValueError, match=message):
            write_bop_frame(**arguments)
        assert not (tmp_path / "test" / "000000" / "rgb").exists()

    def test_visible_outside_amodal(self, tmp_path, frame):
        records = _records(frame)
        records[1].visible_mask = np.ones((48, 64), bool)
        intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
        with pytest.raises(ValueError, match="object 1: visible mask has pixels outside"):
            write_bop_frame(str(tmp_path), "test", 0, 0, frame.rgb, frame.depth_m, intrinsics, records)

    def test_corrupt_existing_json_is_not_overwritten(self, tmp_path, frame, files):
        _write_dataset(tmp_path, frame, files)
        path = tmp_path / "test" / "000005" / "scene_gt.json"
        path.write_text("{ broken")
        intrinsics = CameraIntrinsics.from_matrix(frame.K, width=64, height=48)
        with pytest.raises(InputError, match="not valid JSON"):
            write_bop_frame(str(tmp_path), "test", 5, 2, frame.rgb, frame.depth_m, intrinsics, _records(frame))
        assert path.read_text() == "{ broken"
        assert not (tmp_path / "test" / "000005" / "rgb" / "000002.png").exists()

    @pytest.mark.parametrize("obj_id", [-1, 1_000_000, "1", 1.0])
    def test_bad_model_id(self, tmp_path, files, obj_id):
        with pytest.raises(ValueError, match="obj_id"):
            write_bop_models(str(tmp_path), {obj_id: files.box_mesh((0.1, 0.1, 0.1))})
