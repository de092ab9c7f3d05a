"""Image-to-3D generators: input framing, default-view cameras, closing meshes, the conversion
into a GeneratedShape (with a synthetic mesh standing in for the model), and set-up errors."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest
import trimesh

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.image_to_3d import (
    Hunyuan3DConfig,
    Hunyuan3DGenerator,
    InstantMeshConfig,
    InstantMeshGenerator,
    hunyuan3d_view,
    instantmesh_view,
    make_watertight,
    object_image,
    pinhole_from_fov,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.geometry.render import render_mesh
from scenecomplete.model import CameraIntrinsics, RGBDFrame
from scenecomplete.stages.contracts import (
    AmodalView,
    GeneratedShape,
    GenerationInput,
    Generator,
    SceneContext,
)
from scenecomplete.stages.registry import load_backend_config

H, W = 60, 80


def _amodal() -> AmodalView:
    mask = np.zeros((H, W), np.uint8)
    cv2.ellipse(mask, (50, 25), (20, 10), 0, 0, 360, 1, -1)
    mask = mask.astype(bool)
    rgb = np.full((H, W, 3), 255, np.uint8)
    rgb[mask] = (30, 160, 60)
    return AmodalView(mask=mask, rgb=rgb, crop=(25, 10, 75, 40))


def _request() -> GenerationInput:
    amodal = _amodal()
    intrinsics = CameraIntrinsics(fx=70.0, fy=70.0, cx=W / 2 - 0.5, cy=H / 2 - 0.5, width=W, height=H)
    frame = RGBDFrame("scene", amodal.rgb.copy(), np.ones((H, W), np.float32), intrinsics)
    context = SceneContext(frame=frame, table_plane=None, masks=amodal.mask[None])
    return GenerationInput(object_index=0, context=context, amodal=amodal, points=np.zeros((0, 3)))


def _project(pose: np.ndarray, intrinsics: CameraIntrinsics, point) -> tuple[float, float, float]:
    p = pose[:3, :3] @ np.asarray(point, float) + pose[:3, 3]
    return intrinsics.fx * p[0] / p[2] + intrinsics.cx, intrinsics.fy * p[1] / p[2] + intrinsics.cy, p[2]


def _raw_model_output() -> trimesh.Trimesh:
    """What a generator might return: a coloured sphere with a hole, and a small floater."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    keep = sphere.triangles_center[:, 2] < 0.7  # punch a hole at the top
    sphere.update_faces(keep)
    sphere.remove_unreferenced_vertices()
    sphere.visual.vertex_colors = np.tile([200, 40, 40, 255], (len(sphere.vertices), 1)).astype(np.uint8)
    floater = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    floater.apply_translation([0.0, 0.0, 1.2])
    floater.visual.vertex_colors = np.tile([0, 0, 0, 255], (len(floater.vertices), 1)).astype(np.uint8)
    return trimesh.util.concatenate([sphere, floater])


# ---------------------------------------------------------------------------- input and views


class TestObjectImage:
    def test_centred_rgba(self):
        image = object_image(_amodal(), 320, 0.85)
        assert image.shape == (320, 320, 4) and image.dtype == np.uint8
        alpha = image[..., 3] > 0
        ys, xs = np.nonzero(alpha)
        assert abs((xs.max() - xs.min() + 1) - 0.85 * 320) <= 2  # the longer side (width)
        assert abs((xs.max() + xs.min()) / 2 - 159.5) <= 1 and abs((ys.max() + ys.min()) / 2 - 159.5) <= 1
        assert np.all(image[~alpha, :3] == 255)
        inside = cv2.erode((image[..., 3] == 255).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)  # off the blur
        assert np.all(np.abs(image[inside, :3].astype(int) - (30, 160, 60)).max(-1) <= 2)

    def test_empty_mask(self):
        from scenecomplete.backends.foundation.image_to_3d import GenerationError

        view = AmodalView(mask=np.zeros((4, 4), bool), rgb=np.full((4, 4, 3), 255, np.uint8), crop=(0, 0, 4, 4))
        with pytest.raises(GenerationError, match="empty"):
            object_image(view, 64)


class TestViews:
    def test_pinhole_from_fov(self):
        k = pinhole_from_fov(30.0, 320)
        assert k.fx == pytest.approx(160 / np.tan(np.deg2rad(15))) and (k.cx, k.width) == (159.5, 320)

    def test_instantmesh_view_matches_its_camera_util(self):
        # InstantMesh's center_looking_at_camera_pose (OpenGL c2w, z up), written out here.
        e, r = np.deg2rad(20.0), 4.5
        position = r * np.array([np.cos(e), 0.0, np.sin(e)])
        z = position / np.linalg.norm(position)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        c2w_gl = np.eye(4)
        c2w_gl[:3, :3] = np.stack([x, y, z], axis=1)
        c2w_gl[:3, 3] = position
        c2w_cv = c2w_gl @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL -> OpenCV camera axes
        assert np.allclose(instantmesh_view(20.0, 0.0, 4.5), np.linalg.inv(c2w_cv), atol=1e-9)

    def test_instantmesh_view_orientation(self):
        k = pinhole_from_fov(30.0, 320)
        pose = instantmesh_view(20.0, 0.0, 4.5)
        cu, cv, cz = _project(pose, k, [0, 0, 0])
        assert (cu, cv) == pytest.approx((k.cx, k.cy))
        assert _project(pose, k, [0, 0, 0.5])[1] < cv  # z is up
        assert _project(pose, k, [0.5, 0, 0])[2] < cz  # the input view is on +x
        assert _project(pose, k, [0, 0.5, 0])[0] > cu  # azimuth grows to the right

    def test_hunyuan3d_front_view(self):
        k = pinhole_from_fov(30.0, 512)
        pose = hunyuan3d_view(0.0, 0.0, 4.4)
        assert np.allclose(pose[:3, :3], np.diag([1, -1, -1])) and np.allclose(pose[:3, 3], [0, 0, 4.4])
        cu, cv, cz = _project(pose, k, [0, 0, 0])
        assert _project(pose, k, [0, 0.5, 0])[1] < cv  # y is up
        assert _project(pose, k, [0, 0, 0.5])[2] < cz  # the front faces +z
        assert _project(pose, k, [0.5, 0, 0])[0] > cu


# ---------------------------------------------------------------------------- closing


class TestMakeWatertight:
    def test_closed_mesh_as_is(self):
        box = trimesh.creation.box((1, 2, 3))
        closed, method = make_watertight(box)
        assert method == "as_is" and closed.is_watertight and closed.volume == pytest.approx(6.0)

    def test_hole_and_floater(self):
        closed, method = make_watertight(_raw_model_output())
        assert method == "close_holes" and closed.is_watertight
        assert len(closed.split(only_watertight=False)) == 1  # the floater is gone
        assert closed.volume == pytest.approx(4 / 3 * np.pi * 0.8**3, rel=0.08)
        colours = np.asarray(closed.visual.vertex_colors)[:, :3]
        assert np.all(colours == (200, 40, 40))  # the sphere's colour, carried over

    def test_overlapping_closed_shells_are_united(self):
        a = trimesh.creation.box((1, 1, 1))
        b = trimesh.creation.box((1, 1, 1))
        b.apply_translation([0.5, 0, 0])
        closed, method = make_watertight(trimesh.util.concatenate([a, b]))
        assert method == "union" and closed.is_watertight and closed.volume == pytest.approx(1.5, rel=1e-4)

    def test_open_sheet_is_wrapped(self):
        sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
        closed, method = make_watertight(sheet, resolution=32)
        assert method in ("close_holes", "voxel_wrap") and closed.is_watertight and closed.volume > 0

    def test_inside_out_shell_is_turned(self):
        box = trimesh.creation.box((1, 1, 1))
        box.invert()
        closed, _ = make_watertight(box)
        assert closed.volume == pytest.approx(1.0)

    def test_decimates_above_the_budget(self):
        sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
        closed, _ = make_watertight(sphere, max_faces=2000)
        assert len(closed.faces) <= 2000 and closed.is_watertight

    def test_empty(self):
        from scenecomplete.backends.foundation.image_to_3d import GenerationError

        with pytest.raises(GenerationError, match="empty"):
            make_watertight(trimesh.Trimesh())


# ---------------------------------------------------------------------------- the stage around the model


class _StandInInstantMesh(InstantMeshGenerator):
    """The InstantMesh adapter with the model call replaced by a synthetic mesh."""

    def _check_available(self):
        pass

    def reconstruct(self, image, seed):
        self.seen = (image.shape, seed)
        return _raw_model_output()


class _StandInHunyuan(Hunyuan3DGenerator):
    def _check_available(self):
        pass

    def reconstruct(self, image, seed):
        self.seen = (image.shape, seed)
        return trimesh.creation.box((1.2, 1.8, 0.9))


class TestGenerate:
    def test_instantmesh_shape(self):
        config = InstantMeshConfig(view_size=128)
        generator = _StandInInstantMesh(config)
        assert isinstance(generator, Generator)
        shape = generator.generate(_request(), seed=5)
        assert isinstance(shape, GeneratedShape) and shape.metric is False
        assert generator.seen == ((320, 320, 4), 5)
        assert shape.mesh.is_watertight and len(shape.mesh.split(only_watertight=False)) == 1
        assert np.allclose(shape.view_pose.as_matrix(), instantmesh_view(20.0, 0.0, 4.5))
        assert shape.view_intrinsics == pinhole_from_fov(30.0, 128)
        # The default view sees the mesh, centred, in its colours.
        render = render_mesh(shape.mesh, shape.view_intrinsics, shape.view_pose.as_matrix())
        assert render.mask[64, 64] and render.mask.mean() > 0.05
        assert not render.mask[0].any() and not render.mask[:, 0].any()
        assert render.has_colour == (True,)

    def test_hunyuan3d_shape(self):
        generator = _StandInHunyuan(Hunyuan3DConfig(view_size=96))
        shape = generator.generate(_request(), seed=0)
        assert generator.seen == ((512, 512, 4), 0)
        assert shape.metric is False and shape.mesh.is_watertight
        assert np.allclose(shape.view_pose.as_matrix(), hunyuan3d_view(0.0, 0.0, 4.4))
        render = render_mesh(shape.mesh, shape.view_intrinsics, shape.view_pose.as_matrix())
        assert render.mask[48, 48]
        # The front face (+z, 1.2 x 1.8) faces the camera: taller than wide in the image.
        ys, xs = np.nonzero(render.mask)
        assert (ys.max() - ys.min()) > (xs.max() - xs.min())

    def test_configs_come_from_the_registry(self):
        assert isinstance(load_backend_config("generate", "instantmesh"), InstantMeshConfig)
        assert isinstance(load_backend_config("generate", {"backend": "hunyuan3d", "steps": 20}), Hunyuan3DConfig)


# ---------------------------------------------------------------------------- set-up errors


@pytest.fixture
def fake_instantmesh(tmp_path):
    """A clone-shaped folder with every file the adapter checks (empty code, dummy weights)."""
    repo = tmp_path / "InstantMesh"
    for name in ("src/__init__.py", "src/utils/__init__.py", "src/utils/train_util.py", "src/utils/camera_util.py"):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        (repo / name).write_text("")
    (repo / "src/models").mkdir()
    (repo / "src/models/__init__.py").write_text("")
    (repo / "src/models/lrm_mesh.py").write_text("")
    (repo / "zero123plus").mkdir()
    (repo / "zero123plus/pipeline.py").write_text("")
    (repo / "configs").mkdir()
    (repo / "configs/instant-mesh-large.yaml").write_text("model_config: {}\n")
    (repo / "ckpts").mkdir()
    (repo / "ckpts/diffusion_pytorch_model.bin").write_bytes(b"unet")
    (repo / "ckpts/instant_mesh_large.ckpt").write_bytes(b"lrm")
    zero = tmp_path / "zero123plus"
    zero.mkdir()
    (zero / "model_index.json").write_text("{}")
    dino = tmp_path / "dino"
    dino.mkdir()
    (dino / "config.json").write_text("{}")
    (dino / "preprocessor_config.json").write_text("{}")
    config = InstantMeshConfig(repo_dir=str(repo), zero123plus_dir=str(zero), dino_dir=str(dino), device="cpu")
    yield config
    for name in [n for n in sys.modules if n == "src" or n.startswith("src.")]:
        del sys.modules[name]


class TestInstantMeshSetUp:
    def test_no_clone(self, monkeypatch):
        monkeypatch.delenv(_common.WEIGHTS_ROOT_ENV, raising=False)
        with pytest.raises(BackendUnavailable, match=r"repo_dir.*git clone https://github.com/TencentARC/InstantMesh"):
            InstantMeshConfig().build()

    def test_not_a_clone(self, tmp_path):
        with pytest.raises(BackendUnavailable, match=r"lacks src/__init__.py.*zero123plus/pipeline.py"):
            InstantMeshConfig(repo_dir=str(tmp_path)).build()

    def test_missing_checkpoints(self, fake_instantmesh):
        (fake_instantmesh.repo_path() / "ckpts/instant_mesh_large.ckpt").unlink()
        with pytest.raises(BackendUnavailable, match=r"instant_mesh_large\.ckpt.*huggingface-cli download TencentARC/InstantMesh"):
            fake_instantmesh.build()

    def test_missing_zero123plus(self, fake_instantmesh, tmp_path):
        config = fake_instantmesh.model_copy(update={"zero123plus_dir": str(tmp_path / "nowhere")})
        with pytest.raises(BackendUnavailable, match=r"zero123plus_dir.*does not exist.*sudo-ai/zero123plus-v1.2"):
            config.build()

    def test_missing_dependency_of_its_code(self, fake_instantmesh):
        (fake_instantmesh.repo_path() / "src/models/lrm_mesh.py").write_text("import nvdiffrast_not_installed_here\n")
        with pytest.raises(BackendUnavailable, match=r"nvdiffrast_not_installed_here.*nvdiffrast"):
            fake_instantmesh.build()
        assert "src" not in sys.modules  # nothing half-imported is left behind

    def test_needs_cuda(self, fake_instantmesh):
        with pytest.raises(BackendUnavailable, match="CUDA"):
            fake_instantmesh.build()
        assert sys.modules["src"].__file__.startswith(str(fake_instantmesh.repo_path()))

    def test_key_version_follows_the_weights(self, fake_instantmesh):
        before = fake_instantmesh.key_version()
        assert before.startswith("1+ckpt_dir.") and "+config." in before
        (fake_instantmesh.repo_path() / "ckpts/instant_mesh_large.ckpt").write_bytes(b"other weights")
        assert fake_instantmesh.key_version() != before
        params = fake_instantmesh.key_params()
        assert not {"repo_dir", "ckpt_dir", "zero123plus_dir", "dino_dir", "device"} & set(params)
        assert fake_instantmesh.uses_gpu()


class TestHunyuan3DSetUp:
    def test_package_missing(self):
        pytest.importorskip("torch")
        if "hy3dgen" in sys.modules or _installed("hy3dgen"):
            pytest.skip("hy3dgen is installed here")
        with pytest.raises(BackendUnavailable, match=r"hy3dgen.*pip install --no-deps hy3dgen"):
            Hunyuan3DConfig(model_dir="/nowhere").build()

    def test_weights_missing(self, tmp_path):
        with pytest.raises(BackendUnavailable, match=r"lacks hunyuan3d-dit-v2-0/config\.yaml.*tencent/Hunyuan3D-2"):
            Hunyuan3DConfig(model_dir=str(tmp_path)).weights_path("model_dir")

    def test_weights_layout(self, tmp_path):
        sub = tmp_path / "hunyuan3d-dit-v2-0"
        sub.mkdir()
        (sub / "config.yaml").write_text("model: {}\n")
        (sub / "model.fp16.safetensors").write_bytes(b"\0" * 8)
        config = Hunyuan3DConfig(model_dir=str(tmp_path), device="cpu")
        assert config.weights_path("model_dir") == sub
        assert config.key_version().startswith("1+model_dir.") and "model_dir" not in config.key_params()


def _installed(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None
