"""Generate stage over image-to-3D models: InstantMesh (the paper's) and Hunyuan3D-2.

Both take the inpaint stage's amodal view and return a closed mesh in the model's own frame and
scale (``metric=False``), with the camera of the model's *default view*: where a camera must
be to see the mesh as the input image shows it, which the scale stage renders to match
descriptors against the observation.

Shared steps (:class:`ImageTo3DGenerator`):

1. **Input image** (:func:`object_image`): the amodal object cut out of the full frame, scaled
   so its longer side is ``foreground_ratio`` of a ``input_size`` square, centred, RGBA with
   alpha = amodal mask and white RGB elsewhere (what InstantMesh's ``resize_foreground(0.85)``
   and Hunyuan3D-2's ``ImageProcessorV2`` produce from a background-removed photo).
2. **Model**: :meth:`ImageTo3DGenerator.reconstruct` (one per model, below), seeded through a
   ``torch.Generator`` on the model's device.
3. **Closing** (:func:`~scenecomplete.backends.foundation.mesh_closing.make_watertight`): the
   raw mesh is made watertight, keeping its vertex colours.
4. **Default view** and its pinhole camera, from the model's conventions (below).

**InstantMesh** (``generate.instantmesh``). Zero123++ v1.2 turns the image into six views
(azimuths 30-330 degrees in steps of 60, elevations alternating 20 and -10, relative to the
input view), InstantMesh's LRM reconstructs a triplane from them and FlexiCubes extracts a
mesh with vertex colours. The LRM frame is z-up with the input view's camera on the +x axis
(azimuth 0; ``src/utils/camera_util.py`` of InstantMesh). The mesh is kept in that frame (the
upstream ``save_obj`` flips z, a reflection, which is not applied here). Default view: the
paper's scaling render (SceneComplete's ``generate_3d_mesh.py``): elevation 20 degrees, azimuth 0,
distance 4.5, field of view 30 degrees, looking at the origin, z up. InstantMesh is not on PyPI;
its code is loaded from a clone (``repo_dir``) with ``importlib`` (see :func:`import_instantmesh`).

**Hunyuan3D-2** (``generate.hunyuan3d``), through the ``hy3dgen`` package: a flow-matching DiT
over a shape VAE, conditioned on DINOv2 features of the image, surface by marching cubes at
``octree_resolution``. Its meshes are y-up, centred in ``[-1, 1]^3``, facing +z (the input
image is the front view, rendered by its texture pipeline at elevation 0, azimuth 0).
Default view: camera on the +z axis at ``view_distance`` looking at the origin, y up. The image
encoder sees the object re-centred with a 15 % border, so a 30 degree camera at 4.4 units sees
a unit-radius object at about the input's size. The shape model has no colours; the mesh is
grey.

Both conventions are read from the models' code; ``docs/foundation.md`` says how to check them."""

from __future__ import annotations

import importlib
import importlib.util
import logging
import os
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import cv2
import numpy as np
import trimesh
from pydantic import Field

from scenecomplete.backends.foundation._common import (
    DIFFUSERS_FILES,
    WEIGHTS_ROOT_ENV,
    TorchBackendConfig,
    Weights,
    find_local_dir,
    load_once,
    release,
    require,
)
from scenecomplete.backends.foundation.instantmesh_code import (
    INSTANTMESH_CLONE,
    file_digest,
    import_instantmesh,
    torch_load,
)
from scenecomplete.backends.foundation.mesh_closing import GenerationError, make_watertight
from scenecomplete.errors import BackendUnavailable
from scenecomplete.geometry.transforms import look_at, rigid_inverse
from scenecomplete.model import CameraIntrinsics, Pose
from scenecomplete.stages.checks import Check, probe
from scenecomplete.stages.contracts import AmodalView, GeneratedShape, GenerationInput
from scenecomplete.stages.shared import bounding_box

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)



# ---------------------------------------------------------------------------- input image


def object_image(amodal: AmodalView, size: int, foreground_ratio: float = 0.85) -> np.ndarray:
    """The model input: the amodal object centred in a square, RGBA.

    Args:
        amodal: the inpaint stage's view (full-frame mask and object-on-white RGB).
        size: side of the square, pixels.
        foreground_ratio: the object's longer side as a share of ``size``.

    Returns:
        ``(size, size, 4)`` uint8: RGB white outside the object, alpha 255 on it, 0 elsewhere.
    """
    if not amodal.mask.any():
        raise GenerationError("the amodal mask is empty: nothing to reconstruct")
    x0, y0, x1, y1 = bounding_box(amodal.mask)
    rgba = np.zeros((y1 - y0, x1 - x0, 4), np.uint8)
    rgba[..., :3] = amodal.rgb[y0:y1, x0:x1]
    rgba[..., 3] = amodal.mask[y0:y1, x0:x1] * 255
    rgba[rgba[..., 3] == 0, :3] = 255
    longest = max(rgba.shape[:2])
    factor = foreground_ratio * size / longest
    height, width = max(1, round(rgba.shape[0] * factor)), max(1, round(rgba.shape[1] * factor))
    resized = cv2.resize(rgba, (width, height), interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)
    out = np.zeros((size, size, 4), np.uint8)
    out[..., :3] = 255
    top, left = (size - height) // 2, (size - width) // 2
    out[top : top + height, left : left + width] = resized
    out[out[..., 3] == 0, :3] = 255  # resampling bled object colour into transparent pixels
    return out


# ---------------------------------------------------------------------------- default views


def pinhole_from_fov(fov_deg: float, size: int) -> CameraIntrinsics:
    """A square pinhole camera of ``size`` pixels with a ``fov_deg`` field of view, centred."""
    focal = 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)
    return CameraIntrinsics(fx=focal, fy=focal, cx=(size - 1) / 2, cy=(size - 1) / 2, width=size, height=size)


def instantmesh_view(elevation_deg: float, azimuth_deg: float, distance: float) -> np.ndarray:
    """Camera-from-mesh of InstantMesh's orbit camera (z up, azimuth 0 on +x, towards +y)."""
    e, a = np.deg2rad(elevation_deg), np.deg2rad(azimuth_deg)
    position = distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return rigid_inverse(look_at(position, np.zeros(3), np.array([0.0, 0.0, 1.0])))


def hunyuan3d_view(elevation_deg: float, azimuth_deg: float, distance: float) -> np.ndarray:
    """Camera-from-mesh of a Hunyuan3D-2 view (y up, azimuth 0 on +z, the front)."""
    e, a = np.deg2rad(elevation_deg), np.deg2rad(azimuth_deg)
    position = distance * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    return rigid_inverse(look_at(position, np.zeros(3), np.array([0.0, 1.0, 0.0])))


# ---------------------------------------------------------------------------- shared backend


class ImageTo3DConfig(TorchBackendConfig):
    """Fields every image-to-3D backend shares (input framing, closing)."""

    input_size: int = Field(default=320, ge=64, description="Side of the square model input, pixels.")
    foreground_ratio: float = Field(
        default=0.85, gt=0.1, le=1.0, description="The object's longer side as a share of the model input."
    )
    min_component_share: float = Field(
        default=0.02, ge=0.0, lt=1.0, description="Mesh components with less surface area share are floaters (dropped)."
    )
    repair_resolution: int = Field(
        default=128, ge=16, le=512, description="Voxel-wrap grid cells along the longest side (the last repair step)."
    )
    max_faces: int = Field(default=50000, ge=500, description="Meshes with more faces are decimated (if they stay closed).")


class ImageTo3DGenerator:
    """Base of the image-to-3D generators: the steps of the module docstring around one model
    call, :meth:`reconstruct`, which each model implements (and a test may replace)."""

    def __init__(self, config: ImageTo3DConfig) -> None:
        self.config = config
        self._check_available()

    def _check_available(self) -> None:
        """Raise :class:`BackendUnavailable` now when a package, clone or weights are missing."""
        raise NotImplementedError

    def generate(self, request: GenerationInput, seed: int) -> GeneratedShape:
        """A closed mesh of the object in the model's frame, with its default view."""
        cfg = self.config
        image = object_image(request.amodal, cfg.input_size, cfg.foreground_ratio)
        raw = self.reconstruct(image, seed)
        mesh, method = make_watertight(
            raw, min_component_share=cfg.min_component_share, resolution=cfg.repair_resolution, max_faces=cfg.max_faces
        )
        log.debug("%s: %d faces, closed by %s", type(self).__name__, len(mesh.faces), method)
        view_pose, view_intrinsics = self.default_view()
        return GeneratedShape(mesh=mesh, view_pose=view_pose, view_intrinsics=view_intrinsics, metric=False)

    def reconstruct(self, image: np.ndarray, seed: int) -> trimesh.Trimesh:
        """The model's raw mesh for a ``(S, S, 4)`` uint8 RGBA input, in the model's frame."""
        raise NotImplementedError

    def default_view(self) -> tuple[Pose, CameraIntrinsics]:
        """Camera-from-mesh pose and pinhole camera of the model's default view."""
        raise NotImplementedError


# ---------------------------------------------------------------------------- InstantMesh

INSTANTMESH_CKPTS = (
    "On a machine with network: huggingface-cli download TencentARC/InstantMesh diffusion_pytorch_model.bin "
    "{ckpt}.ckpt --local-dir <ckpt_dir> (the clone's ckpts/ folder is the default)"
)


class InstantMeshConfig(ImageTo3DConfig):
    """InstantMesh (Zero123++ multiview diffusion, then a sparse-view LRM with FlexiCubes), from a clone."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "instantmesh"
    version: ClassVar[str] = "1"
    weights: ClassVar[dict[str, Weights]] = {
        "zero123plus_dir": Weights("sudo-ai/zero123plus-v1.2", "zero123plus-v1.2", "Zero123++ v1.2", ("model_index.json",),
                                   include=DIFFUSERS_FILES),
        # Only its configs: the encoder's weights are in InstantMesh's checkpoint.
        "dino_dir": Weights("facebook/dino-vitb16", "dino-vitb16", "DINO ViT-B/16 (InstantMesh's image encoder)",
                            include=("config.json", "preprocessor_config.json")),
        "ckpt_dir": Weights("TencentARC/InstantMesh", "instantmesh-ckpts", "InstantMesh checkpoints", ("diffusion_pytorch_model.bin",)),
    }
    packages: ClassVar[tuple[str, ...]] = ("torch", "diffusers", "omegaconf", "einops", "xatlas", "nvdiffrast")
    install_hint: ClassVar[str] = INSTANTMESH_CLONE
    manual_setup: ClassVar[tuple[str, ...]] = (
        "git clone https://github.com/TencentARC/InstantMesh {dir}/InstantMesh",
        "pip install omegaconf einops PyMCubes xatlas plyfile git+https://github.com/NVlabs/nvdiffrast",
    )
    cuda_only: ClassVar[bool] = True
    gpu_need_gib: ClassVar[float] = 16.0  # Zero123++ (~1 B, float16) + the LRM (~0.5 B, float32) and FlexiCubes

    repo_dir: str | None = Field(default=None, description="The InstantMesh clone (its src/, zero123plus/ and configs/).")
    model: Literal["instant-mesh-large", "instant-mesh-base"] = Field(
        default="instant-mesh-large", description="Model config under configs/ (the paper used instant-mesh-large)."
    )
    ckpt_dir: str | None = Field(
        default=None,
        description="Folder with diffusion_pytorch_model.bin and <model>.ckpt (None: $SCENECOMPLETE_WEIGHTS_DIR/instantmesh-ckpts if there, else <repo_dir>/ckpts).",
    )
    zero123plus_dir: str | None = Field(
        default=None, description="Diffusers folder of sudo-ai/zero123plus-v1.2 (None: $SCENECOMPLETE_WEIGHTS_DIR/zero123plus-v1.2)."
    )
    dino_dir: str | None = Field(
        default=None,
        description="Folder of facebook/dino-vitb16, the LRM encoder's config (None: $SCENECOMPLETE_WEIGHTS_DIR/dino-vitb16).",
    )
    diffusion_steps: int = Field(default=75, ge=1, description="Zero123++ denoising steps (InstantMesh's default).")
    guidance_scale: float = Field(default=4.0, ge=0.0, description="Zero123++ classifier-free guidance.")
    views: Literal[4, 6] = Field(default=6, description="Generated views the LRM uses (4: views 0, 2, 4, 5).")
    input_radius: float = Field(default=4.0, gt=0.0, description="Radius of the LRM's input cameras (InstantMesh's --scale x 4).")
    view_elevation_deg: float = Field(default=20.0, ge=-89.0, le=89.0, description="Default view's elevation, degrees.")
    view_distance: float = Field(default=4.5, gt=0.0, description="Default view's distance from the origin, mesh units.")
    view_fov_deg: float = Field(default=30.0, gt=1.0, lt=120.0, description="Default view's field of view, degrees.")
    view_size: int = Field(default=320, ge=32, description="Default view's image side, pixels.")
    allow_pickle_checkpoints: bool = Field(
        default=False,
        description="Load .ckpt/.bin files that need full unpickling (runs code from the file: only for files you trust).",
    )

    def build(self) -> InstantMeshGenerator:
        return InstantMeshGenerator(self)

    def repo_path(self) -> Path:
        """The clone, checked for the files this adapter uses."""
        return find_local_dir(
            self.repo_dir,
            owner="InstantMeshConfig.repo_dir",
            folder="InstantMesh",
            markers=("src/__init__.py", "src/models/lrm_mesh.py", "zero123plus/pipeline.py", f"configs/{self.model}.yaml"),
            what="the InstantMesh code",
            how_to_get=INSTANTMESH_CLONE,
        )

    def weights_path(self, field: str) -> Path:
        spec = self.weights[field]
        if field == "ckpt_dir":
            fetched = Path(os.environ.get(WEIGHTS_ROOT_ENV) or "/nonexistent").expanduser() / spec.folder  # `models fetch`'s
            value: str | None = self.ckpt_dir or str(fetched if fetched.is_dir() else self.repo_path() / "ckpts")
            markers: tuple[str, ...] = ("diffusion_pytorch_model.bin", f"{self.model.replace('-', '_')}.ckpt")
            how = INSTANTMESH_CKPTS.format(ckpt=self.model.replace("-", "_"))
        elif field == "zero123plus_dir":
            value, markers = self.zero123plus_dir, ("model_index.json",)
            how = f"On a machine with network: {spec.download_command('<folder>')}"
        elif field == "dino_dir":
            value, markers = self.dino_dir, ("config.json", "preprocessor_config.json")
            how = f"On a machine with network: {spec.download_command('<folder>')}"
        else:
            raise KeyError(field)
        return find_local_dir(
            value, owner=f"InstantMeshConfig.{field}", folder=spec.folder, markers=markers, what=spec.what, how_to_get=how
        )

    def needed_weights(self) -> dict[str, Weights]:
        checkpoints = ("diffusion_pytorch_model.bin", f"{self.model.replace('-', '_')}.ckpt")
        return {**self.weights, "ckpt_dir": replace(self.weights["ckpt_dir"], include=checkpoints)}

    def checks(self) -> list[Check]:
        return [probe("package", "InstantMesh code (clone)", lambda: str(self.repo_path())), *super().checks()]

    def key_version(self) -> str:
        # The model's architecture is its config file in the clone: hash it with the weights.
        config_digest = file_digest(self.repo_path() / "configs" / f"{self.model}.yaml")
        return f"{super().key_version()}+config.{config_digest}"

    def key_params(self) -> dict[str, Any]:
        params = super().key_params()
        params.pop("repo_dir", None)
        params.pop("allow_pickle_checkpoints", None)  # how files are read, not what they hold
        return params

    def uses_gpu(self) -> bool:
        return True  # FlexiCubes and nvdiffrast run on CUDA only


class InstantMeshGenerator(ImageTo3DGenerator):
    """The ``generate`` stage's InstantMesh backend (see the module docstring)."""

    config: InstantMeshConfig

    def _check_available(self) -> None:
        # What to put where first (clone, weights), then what to install.
        repo = self.config.repo_path()
        for field in self.config.weights:
            self.config.weights_path(field)
        import_instantmesh(repo)
        if not self.config.torch_device().startswith("cuda"):
            raise BackendUnavailable(
                f"InstantMesh needs a CUDA device (FlexiCubes runs on nvdiffrast); the device here is {self.config.torch_device()!r}"
            )
        require("diffusers", backend="generate.instantmesh")
        require("omegaconf", backend="generate.instantmesh", hint="pip install omegaconf")

    def _key(self) -> tuple[Any, ...]:
        cfg = self.config
        return (
            "generate.instantmesh",
            str(cfg.repo_path()),
            cfg.model,
            *(str(cfg.weights_path(f)) for f in sorted(cfg.weights)),
            cfg.input_radius,
            cfg.torch_device(),
            str(cfg.torch_dtype()),
        )

    def models(self) -> tuple[Any, Any, torch.Tensor, dict[str, Any]]:
        """``(zero123plus pipeline, LRM, input cameras, infer_config)``, loaded once per process."""
        return load_once(self._key(), self._load, f"InstantMesh ({self.config.model}) on {self.config.torch_device()}")

    def release(self) -> int:
        """Drop this generator's models from the process cache and free their GPU memory."""
        key = self._key()
        return release(lambda cached: cached == key)

    def _load(self) -> tuple[Any, Any, torch.Tensor, dict[str, Any]]:
        from diffusers import DiffusionPipeline, EulerAncestralDiscreteScheduler
        from omegaconf import OmegaConf

        cfg = self.config
        repo, device, dtype = cfg.repo_path(), cfg.torch_device(), cfg.torch_dtype()
        ckpt_dir = cfg.weights_path("ckpt_dir")
        import_instantmesh(repo)
        train_util = importlib.import_module("src.utils.train_util")
        camera_util = importlib.import_module("src.utils.camera_util")

        conf = OmegaConf.load(repo / "configs" / f"{cfg.model}.yaml")
        # The encoder's config comes from a local folder, never the hub; its weights are in the checkpoint.
        conf.model_config.params.encoder_model_name = str(cfg.weights_path("dino_dir"))
        lrm = train_util.instantiate_from_config(conf.model_config)
        state = torch_load(ckpt_dir / f"{cfg.model.replace('-', '_')}.ckpt", cfg.allow_pickle_checkpoints)["state_dict"]
        prefix = "lrm_generator."
        lrm.load_state_dict({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}, strict=True)
        # The LRM stays float32 (upstream runs it so; FlexiCubes' extraction needs the precision).
        lrm = lrm.to(device).eval()
        lrm.init_flexicubes_geometry(device, fovy=30.0)

        pipe = DiffusionPipeline.from_pretrained(
            str(cfg.weights_path("zero123plus_dir")),
            custom_pipeline=str(repo / "zero123plus" / "pipeline.py"),
            torch_dtype=dtype,
            local_files_only=True,
            trust_remote_code=True,  # the clone's own pipeline file, which the user installed
        )
        pipe.scheduler = EulerAncestralDiscreteScheduler.from_config(pipe.scheduler.config, timestep_spacing="trailing")
        # InstantMesh's fine-tuned Zero123++ UNet renders white backgrounds.
        pipe.unet.load_state_dict(torch_load(ckpt_dir / "diffusion_pytorch_model.bin", cfg.allow_pickle_checkpoints), strict=True)
        pipe.set_progress_bar_config(disable=True)
        pipe = pipe.to(device)
        cameras = camera_util.get_zero123plus_input_cameras(batch_size=1, radius=cfg.input_radius).to(device)
        infer = dict(OmegaConf.to_container(conf.infer_config)) if "infer_config" in conf else {}
        return pipe, lrm, cameras, infer

    def reconstruct(self, image: np.ndarray, seed: int) -> trimesh.Trimesh:
        import torch
        from PIL import Image

        cfg = self.config
        pipe, lrm, cameras, infer = self.models()
        device = cfg.torch_device()
        generator = torch.Generator(device=device).manual_seed(int(seed))
        with torch.inference_mode():
            grid = pipe(
                Image.fromarray(image, "RGBA"),
                num_inference_steps=cfg.diffusion_steps,
                guidance_scale=cfg.guidance_scale,
                generator=generator,
            ).images[0]
            # (960, 640, 3) grid of 3 x 2 views of 320 px -> (6, 3, 320, 320), InstantMesh's order.
            views = torch.from_numpy(np.asarray(grid, np.float32) / 255.0).permute(2, 0, 1)
            views = views.reshape(3, 3, 320, 2, 320).permute(1, 3, 0, 2, 4).reshape(6, 3, 320, 320)
            views = views[None].to(device)
            input_cameras = cameras
            if cfg.views == 4:
                chosen = torch.tensor([0, 2, 4, 5], device=device)
                views, input_cameras = views[:, chosen], cameras[:, chosen]
            planes = lrm.forward_planes(views, input_cameras)
            vertices, faces, colours = lrm.extract_mesh(
                planes, use_texture_map=False, texture_resolution=infer.get("texture_resolution", 1024)
            )
        return trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), vertex_colors=np.asarray(colours), process=False)

    def default_view(self) -> tuple[Pose, CameraIntrinsics]:
        cfg = self.config
        pose = instantmesh_view(cfg.view_elevation_deg, 0.0, cfg.view_distance)
        return Pose.from_matrix(pose), pinhole_from_fov(cfg.view_fov_deg, cfg.view_size)


# ---------------------------------------------------------------------------- Hunyuan3D-2

HY3DGEN_INSTALL = (
    "install Hunyuan3D-2's package: `pip install --no-deps hy3dgen` plus the packages its shape pipeline imports "
    "(einops omegaconf pymeshlab torchvision of the same build as your torch; the full `pip install hy3dgen` also pulls "
    "gradio, rembg and onnxruntime, which the shape model does not need)"
)


class Hunyuan3DConfig(ImageTo3DConfig):
    """Hunyuan3D-2 shape generation (flow-matching DiT over a shape VAE) through the hy3dgen package."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "hunyuan3d"
    version: ClassVar[str] = "1"
    weights: ClassVar[dict[str, Weights]] = {
        "model_dir": Weights("tencent/Hunyuan3D-2", "Hunyuan3D-2", "Hunyuan3D-2 shape model"),
    }
    packages: ClassVar[tuple[str, ...]] = ("torch", "hy3dgen.shapegen")
    install_hint: ClassVar[str] = HY3DGEN_INSTALL
    gpu_need_gib: ClassVar[float] = 8.0  # the DiT (1.1 B, float16) and the shape VAE's decoding chunks

    model_dir: str | None = Field(
        default=None, description="Folder of tencent/Hunyuan3D-2 (None: $SCENECOMPLETE_WEIGHTS_DIR/Hunyuan3D-2)."
    )
    subfolder: str = Field(default="hunyuan3d-dit-v2-0", description="Shape model sub-folder (config.yaml + weights).")
    variant: str | None = Field(default="fp16", description="Weights variant: model.<variant>.safetensors (None: model.safetensors).")
    input_size: int = Field(default=512, ge=64, description="Side of the square model input, pixels (its processor's).")
    steps: int = Field(default=50, ge=1, description="Flow-matching sampling steps.")
    guidance_scale: float = Field(default=5.0, ge=0.0, description="Classifier-free guidance.")
    octree_resolution: int = Field(default=384, ge=64, le=1024, description="Marching-cubes grid resolution.")
    num_chunks: int = Field(default=8000, ge=1000, description="Query points per VAE decoding chunk (memory vs speed).")
    view_elevation_deg: float = Field(default=0.0, ge=-89.0, le=89.0, description="Default view's elevation, degrees.")
    view_distance: float = Field(default=4.4, gt=0.0, description="Default view's distance from the origin, mesh units.")
    view_fov_deg: float = Field(default=30.0, gt=1.0, lt=120.0, description="Default view's field of view, degrees.")
    view_size: int = Field(default=512, ge=32, description="Default view's image side, pixels.")

    def build(self) -> Hunyuan3DGenerator:
        return Hunyuan3DGenerator(self)

    def needed_weights(self) -> dict[str, Weights]:
        files = (f"{self.subfolder}/config.yaml", f"{self.subfolder}/{self.checkpoint_name()}")
        return {"model_dir": replace(self.weights["model_dir"], include=files)}

    def checkpoint_name(self) -> str:
        return f"model.{self.variant}.safetensors" if self.variant else "model.safetensors"

    def weights_path(self, field: str) -> Path:
        if field != "model_dir":
            raise KeyError(field)
        spec = self.weights[field]
        root = find_local_dir(
            self.model_dir,
            owner="Hunyuan3DConfig.model_dir",
            folder=spec.folder,
            markers=(f"{self.subfolder}/config.yaml", f"{self.subfolder}/{self.checkpoint_name()}"),
            what=spec.what,
            how_to_get=f"On a machine with network: huggingface-cli download {spec.hf_id} --include "
            f"'{self.subfolder}/*' --local-dir <folder>",
        )
        return root / self.subfolder


class Hunyuan3DGenerator(ImageTo3DGenerator):
    """The ``generate`` stage's Hunyuan3D-2 backend (see the module docstring)."""

    config: Hunyuan3DConfig

    def _check_available(self) -> None:
        require("hy3dgen.shapegen", backend="generate.hunyuan3d", hint=HY3DGEN_INSTALL)
        self.config.weights_path("model_dir")

    def _key(self) -> tuple[Any, ...]:
        cfg = self.config
        return ("generate.hunyuan3d", str(cfg.weights_path("model_dir")), cfg.variant, cfg.torch_device(), str(cfg.torch_dtype()))

    def models(self) -> Any:
        """The hy3dgen pipeline, loaded once per process."""
        return load_once(self._key(), self._load, f"Hunyuan3D-2 ({self.config.subfolder}) on {self.config.torch_device()}")

    def release(self) -> int:
        """Drop this generator's model from the process cache and free its GPU memory."""
        key = self._key()
        return release(lambda cached: cached == key)

    def _load(self) -> Any:
        shapegen = require("hy3dgen.shapegen", backend="generate.hunyuan3d", hint=HY3DGEN_INSTALL)
        cfg = self.config
        folder = cfg.weights_path("model_dir")
        # from_single_file with explicit local paths: from_pretrained would fall back to a hub download.
        return shapegen.Hunyuan3DDiTFlowMatchingPipeline.from_single_file(
            str(folder / cfg.checkpoint_name()),
            str(folder / "config.yaml"),
            device=cfg.torch_device(),
            dtype=cfg.torch_dtype(),
            use_safetensors=True,
        )

    def reconstruct(self, image: np.ndarray, seed: int) -> trimesh.Trimesh:
        import torch
        from PIL import Image

        cfg = self.config
        pipe = self.models()
        generator = torch.Generator(device=cfg.torch_device()).manual_seed(int(seed))
        meshes = pipe(
            image=Image.fromarray(image, "RGBA"),
            num_inference_steps=cfg.steps,
            guidance_scale=cfg.guidance_scale,
            generator=generator,
            octree_resolution=cfg.octree_resolution,
            num_chunks=cfg.num_chunks,
            output_type="trimesh",
            enable_pbar=False,
        )
        mesh = meshes[0] if isinstance(meshes, (list, tuple)) else meshes
        if mesh is None:
            raise GenerationError("Hunyuan3D-2 extracted no surface (the occupancy never crossed the level)")
        return mesh

    def default_view(self) -> tuple[Pose, CameraIntrinsics]:
        cfg = self.config
        pose = hunyuan3d_view(cfg.view_elevation_deg, 0.0, cfg.view_distance)
        return Pose.from_matrix(pose), pinhole_from_fov(cfg.view_fov_deg, cfg.view_size)
