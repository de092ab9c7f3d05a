"""The FoundationPose adapter: inputs shaped as FoundationPose expects, its pose turned into a
Registration scored like the classical registrar (a stand-in estimator plays FoundationPose),
the process's random state protected, and clear set-up errors."""

from __future__ import annotations

import random
import sys

import numpy as np
import pytest
import torch
import trimesh

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.foundationpose import (
    REFINER_RUN,
    SCORER_RUN,
    FoundationPoseConfig,
    FoundationPoseRegistrar,
    import_foundationpose,
    prepare_inputs,
    preserved_global_rng,
    rigid,
)
from scenecomplete.errors import BackendUnavailable, InputError
from scenecomplete.geometry.render import render_mesh
from scenecomplete.model import CameraIntrinsics, Pose, RGBDFrame
from scenecomplete.stages.contracts import (
    AmodalView,
    GenerationInput,
    Registrar,
    SceneContext,
)
from scenecomplete.stages.pose_scoring import PoseScoring, score_pose
from scenecomplete.stages.registry import load_backend_config
from scenecomplete.stages.shared import lift_mask

H, W = 96, 128
K = CameraIntrinsics(fx=120.0, fy=120.0, cx=W / 2 - 0.5, cy=H / 2 - 0.5, width=W, height=H)


def _true_pose() -> np.ndarray:
    angle = np.deg2rad(30.0)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    pose[:3, 3] = [0.02, -0.01, 0.6]
    return pose


def _scene(nan_depth: bool = False) -> tuple[GenerationInput, trimesh.Trimesh]:
    mesh = trimesh.creation.box((0.1, 0.06, 0.04))
    render = render_mesh(mesh, K, _true_pose())
    depth = render.depth.astype(np.float32)
    depth[~render.mask] = 1.5  # the table behind
    if nan_depth:
        depth[0, :5] = np.nan
        depth[render.mask.nonzero()[0][0], render.mask.nonzero()[1][0]] = np.nan
    rgb = render.rgb.copy()
    frame = RGBDFrame("scene", rgb, depth, K)
    mask = render.mask
    context = SceneContext(frame=frame, table_plane=None, masks=mask[None])
    amodal = AmodalView(mask=mask, rgb=rgb, crop=(0, 0, W, H))
    clean = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    return GenerationInput(0, context, amodal, lift_mask(clean, K, mask)), mesh


class _StandIn:
    """Plays FoundationPose: records its inputs, reseeds the globals as upstream does, returns a
    float32 pose."""

    def __init__(self, pose: np.ndarray) -> None:
        self.pose = pose
        self.calls: list[dict] = []
        self.closed = False
        self.meshes: list = []

    def factory(self, mesh):
        self.meshes.append(mesh)
        return self

    def register(self, K, rgb, depth, ob_mask, iteration):
        self.calls.append(dict(K=K, rgb=rgb, depth=depth, ob_mask=ob_mask, iteration=iteration))
        random.seed(0), np.random.seed(0), torch.manual_seed(0)  # upstream's set_seed(0)
        torch.backends.cudnn.deterministic = True
        return torch.as_tensor(self.pose, dtype=torch.float32)

    def close(self):
        self.closed = True


# ---------------------------------------------------------------------------- pre- and post-processing


class TestInputs:
    def test_shapes_and_types(self):
        request, _ = _scene(nan_depth=True)
        inputs = prepare_inputs(request)
        assert inputs["K"].shape == (3, 3) and inputs["K"].dtype == np.float64
        assert np.allclose(inputs["K"], K.matrix)
        assert inputs["rgb"].shape == (H, W, 3) and inputs["rgb"].dtype == np.uint8
        assert inputs["depth"].shape == (H, W) and inputs["depth"].dtype == np.float32
        assert np.all(np.isfinite(inputs["depth"])) and inputs["depth"][0, 0] == 0.0  # NaN -> 0 (invalid)
        assert inputs["ob_mask"].dtype == bool and np.array_equal(inputs["ob_mask"], request.visible_mask)

    def test_no_depth_in_the_mask(self):
        request, _ = _scene()
        frame = request.context.frame
        depth = frame.depth.copy()
        depth[request.visible_mask] = 0.0
        empty = RGBDFrame("scene", frame.rgb, depth, K)
        context = SceneContext(frame=empty, table_plane=None, masks=request.context.masks)
        with pytest.raises(InputError, match="no valid depth"):
            prepare_inputs(GenerationInput(0, context, request.amodal, request.points))

    def test_rigid_orthonormalises(self):
        pose = _true_pose().astype(np.float32)
        pose[:3, :3] *= 1.0005
        out = rigid(torch.as_tensor(pose))
        assert out.dtype == np.float64 and np.allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.allclose(out, _true_pose(), atol=1e-3)
        with pytest.raises(RuntimeError, match="invalid pose"):
            rigid(np.full((4, 4), np.nan))

    def test_global_rng_is_restored(self):
        random.seed(11), np.random.seed(12), torch.manual_seed(13)
        expected = (random.random(), np.random.random(), torch.rand(1).item())
        random.seed(11), np.random.seed(12), torch.manual_seed(13)
        with preserved_global_rng():
            random.seed(0), np.random.seed(0), torch.manual_seed(0)
        assert (random.random(), np.random.random(), torch.rand(1).item()) == expected


class TestRegister:
    def test_pose_and_score(self):
        request, mesh = _scene(nan_depth=True)
        stand_in = _StandIn(_true_pose())
        config = FoundationPoseConfig(refine_iterations=3)
        registrar = FoundationPoseRegistrar(config, estimator_factory=stand_in.factory)
        assert isinstance(registrar, Registrar)
        state = (random.getstate(), np.random.get_state()[1].copy(), torch.random.get_rng_state().clone())
        registration = registrar.register(request, mesh, Pose.identity())
        # What FoundationPose was given.
        (call,) = stand_in.calls
        assert call["iteration"] == 3 and stand_in.meshes == [mesh] and stand_in.closed
        assert call["depth"].dtype == np.float32 and np.all(np.isfinite(call["depth"]))
        # Its pose, as a Registration scored exactly like the classical registrar's.
        assert np.allclose(registration.pose.as_matrix(), _true_pose(), atol=1e-5)
        expected = score_pose(request.points, mesh, registration.pose.as_matrix(), K, PoseScoring())
        assert (registration.fitness, registration.rmse) == pytest.approx(expected)
        assert registration.fitness > 0.95 and registration.rmse < 0.002
        # Upstream's reseeding did not leak out.
        assert random.getstate() == state[0] and np.array_equal(np.random.get_state()[1], state[1])
        assert torch.equal(torch.random.get_rng_state(), state[2]) and not torch.backends.cudnn.deterministic

    def test_a_wrong_pose_scores_low(self):
        request, mesh = _scene()
        wrong = _true_pose()
        wrong[:3, 3] += [0.03, 0.0, 0.0]
        registration = FoundationPoseRegistrar(FoundationPoseConfig(), _StandIn(wrong).factory).register(
            request, mesh, Pose.identity()
        )
        assert registration.fitness < 0.7

    def test_scoring_fields_reach_score_pose(self):
        request, mesh = _scene()
        pose = _true_pose()
        pose[:3, 3] += [0.004, 0, 0]
        strict = FoundationPoseConfig(inlier_distance=0.001)
        loose = FoundationPoseConfig(inlier_distance=0.02)
        f_strict = FoundationPoseRegistrar(strict, _StandIn(pose).factory).register(request, mesh, Pose.identity()).fitness
        f_loose = FoundationPoseRegistrar(loose, _StandIn(pose).factory).register(request, mesh, Pose.identity()).fitness
        assert f_strict < f_loose


# ---------------------------------------------------------------------------- set-up errors


@pytest.fixture
def fake_clone(tmp_path):
    repo = tmp_path / "FoundationPose"
    repo.mkdir()
    (repo / "Utils.py").write_text("VALUE = 1\n")
    (repo / "estimater.py").write_text("from Utils import VALUE\nclass FoundationPose: pass\n")
    for run in (REFINER_RUN, SCORER_RUN):
        (repo / "weights" / run).mkdir(parents=True)
        (repo / "weights" / run / "config.yml").write_text("run: x\n")
        (repo / "weights" / run / "model_best.pth").write_bytes(run.encode())
    yield repo
    for name in ("Utils", "estimater"):
        sys.modules.pop(name, None)


class TestSetUp:
    def test_not_installed(self, monkeypatch):
        monkeypatch.delenv(_common.WEIGHTS_ROOT_ENV, raising=False)
        with pytest.raises(BackendUnavailable, match=r"not redistributable.*git clone https://github.com/NVlabs/FoundationPose"):
            FoundationPoseConfig().build()

    def test_weights_missing(self, fake_clone):
        (fake_clone / "weights" / SCORER_RUN / "model_best.pth").unlink()
        with pytest.raises(BackendUnavailable, match=rf"lacks weights/{SCORER_RUN}/model_best\.pth"):
            FoundationPoseConfig(repo_dir=str(fake_clone)).build()

    def test_needs_cuda(self, fake_clone):
        with pytest.raises(BackendUnavailable, match="CUDA only"):
            FoundationPoseConfig(repo_dir=str(fake_clone), device="cpu").build()

    def test_imports_from_the_clone(self, fake_clone):
        estimater = import_foundationpose(fake_clone)
        assert estimater.VALUE == 1 and sys.modules["Utils"].__file__ == str(fake_clone / "Utils.py")

    def test_import_failure_names_the_missing_piece(self, fake_clone):
        (fake_clone / "Utils.py").write_text("import pytorch3d_not_built_here\n")
        with pytest.raises(BackendUnavailable, match=r"pytorch3d_not_built_here.*build_all|pytorch3d_not_built_here.*readme"):
            import_foundationpose(fake_clone)
        assert "Utils" not in sys.modules

    def test_keys(self, fake_clone):
        config = FoundationPoseConfig(repo_dir=str(fake_clone))
        before = config.key_version()
        assert before.startswith("1+refiner.") and "+scorer." in before
        (fake_clone / "weights" / REFINER_RUN / "model_best.pth").write_bytes(b"retrained")
        assert config.key_version() != before
        assert not {"repo_dir", "device"} & set(config.key_params())
        assert config.key_params()["refine_iterations"] == 5 and config.uses_gpu()

    def test_from_the_registry(self):
        config = load_backend_config("register", {"backend": "foundationpose", "refine_iterations": 4})
        assert isinstance(config, FoundationPoseConfig) and config.refine_iterations == 4
