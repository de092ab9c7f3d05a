"""GraspNetReader: GraspNet-1Billion scenes, meta.mat annotations, label masks, models."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from scenecomplete.datasets import open_dataset
from scenecomplete.datasets.graspnet import GraspNetReader, read_graspnet_meta, table_plane_from_graspnet
from scenecomplete.datasets.meshes import object_mesh
from scenecomplete.errors import ConfigError, InputError

FRAME_ID = "scene_0000-realsense-0000"
CAMERA_DIR = ("scenes", "scene_0000", "realsense")


def _camera_dir(root):
    return root.joinpath(*CAMERA_DIR)


# ------------------------------------------------------------------------------------ smoke


class TestSmoke:
    def test_scene_ids_per_camera(self, graspnet_root):
        assert GraspNetReader(str(graspnet_root)).scene_ids() == [
            "scene_0000-realsense-0000",
            "scene_0000-realsense-0001",
            "scene_0003-realsense-0000",
        ]
        assert GraspNetReader(str(graspnet_root), camera="kinect").scene_ids() == ["scene_0000-kinect-0000"]

    def test_scene_subset(self, graspnet_root):
        assert GraspNetReader(str(graspnet_root), scenes=[3]).scene_ids() == ["scene_0003-realsense-0000"]

    def test_read_gives_frame_and_ground_truth(self, graspnet_root):
        sample = GraspNetReader(str(graspnet_root)).read(FRAME_ID)
        assert sample.dataset == "graspnet"
        assert sample.frame.scene_id == FRAME_ID
        objects = sample.ground_truth.objects
        assert [o.object_id for o in objects] == [1, 6]
        assert [o.instance_id for o in objects] == [0, 1]
        assert [o.name for o in objects] == ["graspnet_001", "graspnet_006"]
        assert objects[0].mesh_source.endswith("models/001/nontextured.ply")
        assert all(o.mesh_unit_scale == 1.0 and o.amodal_mask is None and o.visible_fraction is None for o in objects)

    def test_iterating_reads_every_frame(self, graspnet_root):
        assert [s.frame.scene_id for s in GraspNetReader(str(graspnet_root))] == GraspNetReader(
            str(graspnet_root)
        ).scene_ids()

    def test_listing_reads_no_file(self, graspnet_root, files):
        for path in graspnet_root.rglob("*"):
            if path.is_file():
                files.corrupt(path)
        assert len(GraspNetReader(str(graspnet_root)).scene_ids()) == 3

    def test_table_plane_is_optional(self, graspnet_root):
        assert GraspNetReader(str(graspnet_root)).read("scene_0003-realsense-0000").ground_truth.table_plane is None

    def test_mesh_loads_in_metres(self, graspnet_root, frame):
        obj = GraspNetReader(str(graspnet_root)).read(FRAME_ID).ground_truth.objects[0]
        np.testing.assert_allclose(object_mesh(obj).extents, frame.objects[0].size_m, atol=1e-9)

    def test_open_dataset_detects_the_layout(self, graspnet_root):
        assert GraspNetReader.detect(str(graspnet_root))
        assert isinstance(open_dataset(str(graspnet_root)), GraspNetReader)

    def test_detect_rejects_other_folders(self, tmp_path, bop_root, upstream_folder):
        for path in (bop_root, upstream_folder, tmp_path / "missing"):
            assert not GraspNetReader.detect(str(path))


# ------------------------------------------------------------------------------------ numbers


class TestNumbers:
    def test_depth_uses_factor_depth(self, graspnet_root, frame):
        depth = GraspNetReader(str(graspnet_root)).read(FRAME_ID).frame.depth
        np.testing.assert_allclose(depth, frame.depth_m, atol=1e-6)

    def test_depth_with_another_factor(self, graspnet_root, frame):
        meta_path = _camera_dir(graspnet_root) / "meta" / "0000.mat"
        meta = scipy.io.loadmat(meta_path)
        meta["factor_depth"] = np.array([[4000.0]])
        scipy.io.savemat(meta_path, {k: v for k, v in meta.items() if not k.startswith("__")})
        depth = GraspNetReader(str(graspnet_root)).read(FRAME_ID).frame.depth
        np.testing.assert_allclose(depth, frame.depth_mm / 4000.0, atol=1e-6)

    def test_poses_intrinsics_and_masks(self, graspnet_root, frame):
        sample = GraspNetReader(str(graspnet_root)).read(FRAME_ID)
        np.testing.assert_allclose(sample.frame.intrinsics.matrix, frame.K)
        np.testing.assert_array_equal(sample.frame.rgb, frame.rgb)
        for loaded, expected in zip(sample.ground_truth.objects, frame.objects, strict=True):
            np.testing.assert_allclose(loaded.pose.as_matrix(), expected.pose_matrix, atol=1e-9)
            np.testing.assert_array_equal(loaded.visible_mask, expected.visible)
            assert loaded.visible_mask.dtype == bool

    def test_table_plane_from_camera_trajectory(self, graspnet_root):
        # The fixture's camera is 0.8 m above the table, looking straight down.
        plane = GraspNetReader(str(graspnet_root)).read(FRAME_ID).ground_truth.table_plane
        np.testing.assert_allclose(plane, [0.0, 0.0, -1.0, 0.8], atol=1e-9)

    def test_table_plane_normal_faces_the_camera_whatever_the_z_sign(self):
        flipped = np.eye(4)  # table frame with z pointing down, 0.8 m in front of the camera
        flipped[:3, 3] = [0.0, 0.0, -0.8]
        plane = table_plane_from_graspnet(np.eye(4), flipped)
        np.testing.assert_allclose(plane, [0.0, 0.0, -1.0, 0.8], atol=1e-9)

    def test_meta_with_one_object_and_no_trailing_axis(self, tmp_path, frame):
        path = tmp_path / "0000.mat"
        scipy.io.savemat(
            path,
            {
                "poses": frame.objects[0].pose_matrix[:3, :4],
                "cls_indexes": np.array([[2]]),
                "intrinsic_matrix": frame.K,
                "factor_depth": np.array([[1000.0]]),
            },
        )
        meta = read_graspnet_meta(str(path))
        assert meta.object_ids.tolist() == [1] and meta.label_values.tolist() == [2]
        assert len(meta.poses) == 1


# ------------------------------------------------------------------------------------ exceptions


def _edit_meta(**changes):
    """A breakage that rewrites meta/0000.mat with fields changed (None removes a field)."""

    def edit(root, files, frame):
        path = _camera_dir(root) / "meta" / "0000.mat"
        meta = {k: v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")}
        for name, value in changes.items():
            if value is None:
                meta.pop(name)
            else:
                meta[name] = value
        scipy.io.savemat(path, meta)

    return edit


def _png(relative, make):
    def write(root, files, frame):
        files.png(_camera_dir(root).joinpath(*relative.split("/")), make(frame))

    return write


def _remove(relative):
    def remove(root, files, frame):
        (root / relative if relative.startswith("models") else _camera_dir(root) / relative).unlink()

    return remove


def _corrupt(relative):
    def corrupt(root, files, frame):
        files.corrupt(_camera_dir(root) / relative)

    return corrupt


def _intrinsics_with(row, column, value):
    K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
    K[row, column] = value
    return K


BREAKAGES = [
    ("missing depth", _remove("depth/0000.png"), "depth/0000.png", "does not exist"),
    ("missing label", _remove("label/0000.png"), "label/0000.png", "does not exist"),
    ("missing meta", _remove("meta/0000.mat"), "meta/0000.mat", "does not exist"),
    ("missing model", _remove("models/006/nontextured.ply"), "models/006/nontextured.ply", "does not exist"),
    ("8-bit depth", _png("depth/0000.png", lambda f: (f.depth_mm // 10).astype(np.uint8)), "depth/0000.png", "16-bit"),
    ("depth size mismatch", _png("depth/0000.png", lambda f: f.depth_mm[:24]), "depth/0000.png", "does not match"),
    ("label size mismatch", _png("label/0000.png", lambda f: np.zeros((24, 32), np.uint8)), "label/0000.png", "does not match"),
    ("colour label", _png("label/0000.png", lambda f: f.rgb), "label/0000.png", "single-channel"),
    ("all-zero depth", _png("depth/0000.png", lambda f: np.zeros_like(f.depth_mm)), "depth/0000.png", "zero or NaN"),
    ("zero focal length", _edit_meta(intrinsic_matrix=_intrinsics_with(0, 0, 0.0)), "meta/0000.mat", "focal length must be positive"),
    ("negative focal length", _edit_meta(intrinsic_matrix=_intrinsics_with(1, 1, -5.0)), "meta/0000.mat", "focal length must be positive"),
    ("zero factor_depth", _edit_meta(factor_depth=np.array([[0.0]])), "meta/0000.mat", "factor_depth"),
    ("corrupt rgb", _corrupt("rgb/0000.png"), "rgb/0000.png", "not a readable image"),
    ("corrupt depth", _corrupt("depth/0000.png"), "depth/0000.png", "not a readable image"),
    ("corrupt label", _corrupt("label/0000.png"), "label/0000.png", "not a readable image"),
    ("corrupt meta", _corrupt("meta/0000.mat"), "meta/0000.mat", "not a readable MATLAB"),
    ("meta without poses", _edit_meta(poses=None), "meta/0000.mat", "missing field 'poses'"),
    ("meta without intrinsics", _edit_meta(intrinsic_matrix=None), "meta/0000.mat", "missing field 'intrinsic_matrix'"),
    ("poses of wrong shape", _edit_meta(poses=np.zeros((4, 4, 2))), "meta/0000.mat", "(3, 4, N)"),
    ("fewer classes than poses", _edit_meta(cls_indexes=np.array([[2]])), "meta/0000.mat", "1 entries but 'poses' has 2"),
    ("class index zero", _edit_meta(cls_indexes=np.array([[0, 7]])), "meta/0000.mat", "integers >= 1"),
    ("pose not a rotation", _edit_meta(poses=np.ones((3, 4, 2))), "meta/0000.mat", "invalid pose"),
    ("intrinsics not 3x3", _edit_meta(intrinsic_matrix=np.eye(4)), "meta/0000.mat", "must be 3x3"),
    ("text in meta", _edit_meta(factor_depth="mm"), "meta/0000.mat", "must be numeric"),
    ("corrupt camera poses", _corrupt("camera_poses.npy"), "camera_poses.npy", "not a plain NPY"),
    (
        "camera poses too short",
        lambda root, files, frame: np.save(_camera_dir(root) / "camera_poses.npy", np.zeros((0, 4, 4))),
        "camera_poses.npy",
        "expected",
    ),
]


class TestExceptions:
    @pytest.mark.parametrize(
        ("break_frame", "named_file", "problem"),
        [pytest.param(*case[1:], id=case[0]) for case in BREAKAGES],
    )
    def test_bad_frame_names_file_and_problem(self, graspnet_root, files, frame, break_frame, named_file, problem):
        break_frame(graspnet_root, files, frame)
        reader = GraspNetReader(str(graspnet_root))
        assert FRAME_ID in reader.scene_ids()
        with pytest.raises(InputError) as caught:
            reader.read(FRAME_ID)
        assert caught.value.source.endswith(named_file)
        assert problem in caught.value.problem

    @pytest.mark.parametrize("scene_id", ["../x", "scene_0000/realsense/0000", "..", ""])
    def test_scene_id_with_path_parts(self, graspnet_root, scene_id):
        with pytest.raises(InputError, match="scene id"):
            GraspNetReader(str(graspnet_root)).read(scene_id)

    @pytest.mark.parametrize(
        "scene_id",
        [
            "scene_0099-realsense-0000",  # no such scene
            "scene_0000-realsense-0007",  # no such frame
            "scene_0000-kinect-0000",  # exists, but this reader reads realsense
            "scene_0000-0000",
            "kitchen",
        ],
    )
    def test_unknown_scene_id(self, graspnet_root, scene_id):
        with pytest.raises(InputError, match="no scene") as caught:
            GraspNetReader(str(graspnet_root)).read(scene_id)
        assert caught.value.source == str(graspnet_root)

    def test_scene_outside_the_requested_subset_is_unknown(self, graspnet_root):
        with pytest.raises(InputError, match="no scene"):
            GraspNetReader(str(graspnet_root), scenes=[3]).read(FRAME_ID)

    def test_requested_scene_that_is_missing(self, graspnet_root):
        with pytest.raises(InputError, match="scene folder does not exist") as caught:
            GraspNetReader(str(graspnet_root), scenes=[0, 42]).scene_ids()
        assert caught.value.source.endswith("scenes/scene_0042")

    def test_unknown_camera(self, graspnet_root):
        with pytest.raises(ConfigError, match="realsense, kinect"):
            GraspNetReader(str(graspnet_root), camera="zed")

    def test_missing_dataset_path(self, tmp_path):
        with pytest.raises(InputError, match="does not exist"):
            GraspNetReader(str(tmp_path / "nowhere"))
