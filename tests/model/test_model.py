"""The data model: validation at construction and exact JSON round trips."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from scenecomplete.errors import InputError
from scenecomplete.model import (
    ArtifactRef,
    CameraIntrinsics,
    FrameRef,
    MeshHypothesis,
    ObjectMask,
    ObjectPrompt,
    ObjectView,
    PlacedObject,
    Pose,
    Provenance,
    RGBDFrame,
    SceneManifest,
    SceneStatus,
    StageTiming,
)


def _ref(name: str) -> ArtifactRef:
    return ArtifactRef(key=f"artifacts/x/y/{name}", sha256="a" * 64, media_type="image/png", size=10)


def _camera(width: int = 8, height: int = 6) -> CameraIntrinsics:
    return CameraIntrinsics(fx=500.0, fy=501.0, cx=width / 2, cy=height / 2, width=width, height=height)


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _manifest() -> SceneManifest:
    prompt = ObjectPrompt(text="red box", score=0.9)
    mask = ObjectMask(object_index=0, prompt=prompt, mask=_ref("m.png"), score=0.8, bbox=(1, 2, 5, 6), area=12)
    provenance = Provenance(stage="generate", backend="superquadric", version="1", params={"k": 2}, seed=3, inputs=("ab",))
    pose = Pose.from_rotation_translation(_rotation(0.3), [0.1, -0.2, 0.7])
    hypothesis = MeshHypothesis(
        object_index=0, mesh=_ref("mesh.ply"), provenance=provenance, pose=pose, score=-1.5,
        score_terms={"depth": -1.0, "free_space": -0.5}, watertight=True,
    )
    placed = PlacedObject(object_index=0, prompt=prompt, mask=mask, mesh=_ref("mesh.ply"), pose=pose, hypotheses=(hypothesis,))
    frame = FrameRef(scene_id="s1", rgb=_ref("rgb.png"), depth=_ref("depth.npy"), intrinsics=_camera())
    return SceneManifest(
        scene_id="s1", status=SceneStatus.COMPLETE, frame=frame, profile="classical",
        stages={"generate": provenance}, objects=(placed,), files={"scene_glb": _ref("scene.glb")},
        timings=(StageTiming(stage="generate", seconds=1.25, calls=4),), metrics={"miou": 0.5},
    )


class TestJsonRoundTrip:
    @pytest.mark.parametrize(
        "model",
        [
            _camera(),
            Pose.from_rotation_translation(_rotation(1.1), [1e-3, 2.0, -3.5]),
            ObjectPrompt(text="yellow elongated object"),
            ObjectView(object_index=2, mask=_manifest().objects[0].mask, points=_ref("p.npy")),
            _manifest(),
        ],
        ids=lambda m: type(m).__name__,
    )
    def test_exact(self, model):
        restored = type(model).model_validate_json(model.model_dump_json())
        assert restored == model

    def test_pose_matrix_survives_json_bit_for_bit(self):
        matrix = np.eye(4)
        matrix[:3, :3] = _rotation(0.123456789)
        matrix[:3, 3] = [0.1 / 3, 2.0 / 7, 1.0 / 9]
        restored = Pose.model_validate_json(Pose.from_matrix(matrix).model_dump_json())
        np.testing.assert_array_equal(restored.as_matrix(), matrix)

    def test_models_are_frozen(self):
        with pytest.raises(ValidationError):
            _camera().fx = 3.0  # type: ignore[misc]


class TestCameraIntrinsics:
    @pytest.mark.parametrize("field,value", [("fx", 0.0), ("fy", -1.0), ("fx", float("nan")), ("cx", float("inf"))])
    def test_rejects_bad_values(self, field, value):
        values = dict(fx=500.0, fy=500.0, cx=4.0, cy=3.0, width=8, height=6)
        values[field] = value
        with pytest.raises(ValidationError):
            CameraIntrinsics(**values)

    def test_matrix_round_trip(self):
        camera = _camera()
        assert CameraIntrinsics.from_matrix(camera.matrix, camera.width, camera.height) == camera

    def test_scaled_keeps_pixel_centres(self):
        camera = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
        half = camera.scaled(0.5)
        assert (half.width, half.height) == (320, 240)
        assert half.cx == pytest.approx(159.5) and half.fx == pytest.approx(300.0)


class TestPose:
    def test_rejects_non_rigid(self):
        with pytest.raises(ValidationError, match="orthonormal"):
            Pose.from_matrix(np.diag([2.0, 1.0, 1.0, 1.0]))
        with pytest.raises(ValidationError, match="reflection"):
            Pose.from_matrix(np.diag([-1.0, 1.0, 1.0, 1.0]))
        bad_row = np.eye(4)
        bad_row[3, 0] = 1.0
        with pytest.raises(ValidationError, match="last row"):
            Pose.from_matrix(bad_row)

    def test_inverse_and_apply(self):
        pose = Pose.from_rotation_translation(_rotation(0.7), [0.3, 0.0, 1.0])
        points = np.random.default_rng(0).normal(size=(10, 3))
        np.testing.assert_allclose(pose.inverse().apply(pose.apply(points)), points, atol=1e-12)
        np.testing.assert_allclose(pose.compose(pose.inverse()).as_matrix(), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(pose.apply([[0, 0, 0]])[0], [0.3, 0.0, 1.0])


class TestRGBDFrame:
    def _arrays(self, height=6, width=8):
        rgb = np.zeros((height, width, 3), np.uint8)
        depth = np.full((height, width), 0.5, np.float32)
        return rgb, depth

    def test_valid_frame_is_read_only(self):
        rgb, depth = self._arrays()
        frame = RGBDFrame("scene-1", rgb, depth, _camera())
        assert frame.valid_depth.all()
        with pytest.raises(ValueError):
            frame.depth[0, 0] = 1.0

    @pytest.mark.parametrize(
        "mutate,message",
        [
            (lambda rgb, depth: (rgb[:, :-1], depth), "does not match depth size"),
            (lambda rgb, depth: (rgb, depth * 0), "zero or NaN everywhere"),
            (lambda rgb, depth: (rgb, depth * np.nan), "zero or NaN everywhere"),
            (lambda rgb, depth: (rgb.astype(np.float32), depth), "must be uint8"),
            (lambda rgb, depth: (rgb, depth.astype(np.float64)), "float32"),
            (lambda rgb, depth: (rgb, -depth), "negative"),
        ],
    )
    def test_rejects_bad_arrays_naming_the_source(self, mutate, message):
        rgb, depth = mutate(*self._arrays())
        with pytest.raises(InputError, match=message) as caught:
            RGBDFrame("scene-1", rgb, depth, _camera(), source="/data/scene-1")
        assert caught.value.source == "/data/scene-1"

    def test_rejects_camera_of_other_size(self):
        rgb, depth = self._arrays()
        with pytest.raises(InputError, match="camera"):
            RGBDFrame("scene-1", rgb, depth, _camera(width=10))

    @pytest.mark.parametrize("scene_id", ["a/b", "..", "x..y", "", "-lead", "a\\b", "sp ace"])
    def test_rejects_unsafe_scene_ids(self, scene_id):
        rgb, depth = self._arrays()
        with pytest.raises(InputError, match="scene id"):
            RGBDFrame(scene_id, rgb, depth, _camera())


class TestIntrinsicsMatrix:
    def test_transposed_matrix_is_refused(self):
        K = _camera().matrix
        with pytest.raises(ValueError, match=r"\[0, 0, 1\]"):
            CameraIntrinsics.from_matrix(K.T, 8, 6)

    def test_frame_leaves_callers_arrays_writable(self):
        rgb = np.zeros((6, 8, 3), np.uint8)
        depth = np.full((6, 8), 0.5, np.float32)
        frame = RGBDFrame("s", rgb, depth, _camera())
        assert rgb.flags.writeable and depth.flags.writeable
        assert not frame.depth.flags.writeable
