"""Register stage over FoundationPose (NVIDIA), model-based mode: mesh + RGB-D + mask -> pose.

FoundationPose's licence (NVIDIA Source Code License) does not allow redistribution, so it is
never vendored here: the user clones it, builds its extensions and downloads its weights, and
points :attr:`FoundationPoseConfig.repo_dir` at the clone::

    git clone https://github.com/NVlabs/FoundationPose && cd FoundationPose
    bash build_all.sh                      # or build_all_conda.sh; needs CUDA, pytorch3d, nvdiffrast
    # weights (Google Drive, see its README) under weights/:
    #   weights/2023-10-28-18-33-37/{config.yml, model_best.pth}   the refiner
    #   weights/2024-01-11-20-02-45/{config.yml, model_best.pth}   the scorer

FoundationPose's code imports its own modules as top-level names (``from Utils import *``) and
its ``Utils.py`` appends its folder to ``sys.path`` when imported (upstream behaviour). The
adapter loads ``Utils.py`` and then ``estimater.py`` from the clone by file location
(``importlib.util.spec_from_file_location``), so this project itself never edits ``sys.path``.
Its weights sit where its code expects them, ``<repo_dir>/weights``; the artifact keys carry a
digest of both folders.

Per call (:meth:`FoundationPoseRegistrar.register`):

1. Inputs, in the forms ``FoundationPose.register`` expects: ``K`` ``(3, 3)`` float64, ``rgb``
   ``(H, W, 3)`` uint8, ``depth`` ``(H, W)`` float32 metres with 0 where invalid (NaN and
   negative values become 0), ``ob_mask`` ``(H, W)`` bool (the object's visible mask), and the
   metric mesh (trimesh, object frame, metres) with its vertex normals.
2. ``FoundationPose(model_pts, model_normals, mesh, scorer, refiner, glctx)`` and
   ``register(K, rgb, depth, ob_mask, iteration=refine_iterations)`` (upstream's default 5, as
   in the paper's code). The scorer and refiner networks and the CUDA rasteriser context are
   loaded once per process; the per-mesh estimator is built per call.
3. The returned ``(4, 4)`` camera-from-mesh pose is re-orthonormalised (it comes back in
   float32) and scored exactly as the classical registrar scores its candidates
   (:func:`scenecomplete.stages.pose_scoring.score_pose`: fitness = share of the
   object's partial-cloud points within ``inlier_distance`` of the mesh surface the camera
   sees under the pose, RMSE over those inliers), so the two registrars' numbers compare.

``FoundationPose.register`` reseeds Python's, NumPy's and torch's global generators
(``set_seed(0)``) and sets cuDNN flags; the adapter restores all of them afterwards, so the
rest of the process is not affected. The ``initial`` pose the stage passes is not used:
model-based FoundationPose searches its own rotation hypotheses around the mask's centre.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import random
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol

import numpy as np
from pydantic import Field

from scenecomplete.backends.foundation._common import (
    TorchBackendConfig,
    Weights,
    find_local_dir,
    load_once,
    release,
    require,
    weights_digest,
)
from scenecomplete.errors import BackendUnavailable, InputError
from scenecomplete.model import Pose
from scenecomplete.stages.checks import Check, probe
from scenecomplete.stages.contracts import GenerationInput, Registration
from scenecomplete.stages.pose_scoring import PoseScoring, score_pose

if TYPE_CHECKING:
    import trimesh

log = logging.getLogger(__name__)

REFINER_RUN = "2023-10-28-18-33-37"
SCORER_RUN = "2024-01-11-20-02-45"
CLONE_HELP = (
    "FoundationPose is not redistributable and is never bundled: `git clone https://github.com/NVlabs/FoundationPose`, "
    "build its extensions (bash build_all.sh; CUDA, pytorch3d, nvdiffrast), put its weights under <clone>/weights/ "
    f"({REFINER_RUN}/ and {SCORER_RUN}/, each with config.yml and model_best.pth, from the Google Drive folder its "
    "README links), and set FoundationPoseConfig.repo_dir to the clone"
)


class PoseEstimator(Protocol):
    """What the adapter needs of a FoundationPose estimator built for one mesh."""

    def register(self, K: np.ndarray, rgb: np.ndarray, depth: np.ndarray, ob_mask: np.ndarray, iteration: int) -> Any:
        """``(4, 4)`` camera-from-mesh pose (array-like)."""


EstimatorFactory = Callable[["trimesh.Trimesh"], PoseEstimator]
"""Builds an estimator for one metric mesh (the seam a test or another estimator plugs into)."""


_SCORING = PoseScoring()


class FoundationPoseConfig(TorchBackendConfig):
    """Model-based 6-DoF pose with FoundationPose from the user's clone; scored like the classical registrar."""

    stage: ClassVar[str] = "register"
    name: ClassVar[str] = "foundationpose"
    version: ClassVar[str] = "1"
    weights: ClassVar[dict[str, Weights]] = {}  # in the clone: see weights_dirs()
    packages: ClassVar[tuple[str, ...]] = ("torch", "nvdiffrast")
    install_hint: ClassVar[str] = CLONE_HELP
    manual_setup: ClassVar[tuple[str, ...]] = (
        "git clone https://github.com/NVlabs/FoundationPose {dir}/FoundationPose",
        "cd {dir}/FoundationPose && bash build_all.sh   # its C++/CUDA extensions (needs CUDA, pytorch3d, nvdiffrast)",
        f"# its weights: from the Google Drive folder its README links, into {{dir}}/FoundationPose/weights/{REFINER_RUN}/"
        f" and .../weights/{SCORER_RUN}/ (config.yml and model_best.pth each)",
    )
    cuda_only: ClassVar[bool] = True
    gpu_need_gib: ClassVar[float] = 4.0  # scorer + refiner networks and its batched hypothesis renders

    repo_dir: str | None = Field(
        default=None, description="The FoundationPose clone (built, weights under weights/; None: $SCENECOMPLETE_WEIGHTS_DIR/FoundationPose)."
    )
    dtype: Literal["auto"] = Field(default="auto", description="FoundationPose chooses its own precision (amp); only 'auto'.")
    refine_iterations: int = Field(default=5, ge=1, le=50, description="Pose refinement iterations (upstream's and the paper's: 5).")
    voxel_size: float = Field(
        default=_SCORING.voxel_size, gt=0.0, description="Scoring: voxel size of the observed cloud, metres."
    )
    max_points: int = Field(default=_SCORING.max_points, ge=50, description="Scoring: observed points kept.")
    inlier_distance: float = Field(
        default=_SCORING.inlier_distance,
        gt=0.0,
        description="Scoring: an observed point this close to the visible surface is an inlier, metres.",
    )
    judge_spacing: float = Field(
        default=_SCORING.judge_spacing,
        gt=0.0,
        description="Scoring: spacing of the visible-side samples fitness is measured against, metres.",
    )

    def build(self) -> FoundationPoseRegistrar:
        return FoundationPoseRegistrar(self)

    def repo_path(self) -> Path:
        """The clone, checked for the code files and the weights this adapter uses."""
        markers: tuple[str, ...] = ("estimater.py", "Utils.py")
        markers += tuple(f"weights/{run}/{name}" for run in (REFINER_RUN, SCORER_RUN) for name in ("config.yml", "model_best.pth"))
        return find_local_dir(
            self.repo_dir,
            owner="FoundationPoseConfig.repo_dir",
            folder="FoundationPose",
            markers=markers,
            what="FoundationPose",
            how_to_get=CLONE_HELP,
        )

    def weights_dirs(self) -> dict[str, Path]:
        repo = self.repo_path()
        return {"refiner": repo / "weights" / REFINER_RUN, "scorer": repo / "weights" / SCORER_RUN}

    def checks(self) -> list[Check]:
        def weights_found() -> str:
            return ", ".join(f"{run} {path} (digest {weights_digest(path)})" for run, path in self.weights_dirs().items())

        clone = probe("package", "FoundationPose clone (code, weights/)", lambda: str(self.repo_path()))
        return [clone, *super().checks(), probe("weights", "FoundationPose refiner and scorer", weights_found)]

    def scoring(self) -> PoseScoring:
        """The pose score's parameters: these fields, the classical registrar's free-space terms."""
        return PoseScoring.of(self)

    def key_version(self) -> str:
        return "+".join([self.version, *(f"{k}.{weights_digest(v)}" for k, v in sorted(self.weights_dirs().items()))])

    def key_params(self) -> dict[str, Any]:
        params = super().key_params()
        params.pop("repo_dir", None)
        return params

    def uses_gpu(self) -> bool:
        return True  # FoundationPose runs on CUDA only


# ---------------------------------------------------------------------------- inputs


def prepare_inputs(request: GenerationInput) -> dict[str, np.ndarray]:
    """``K``, ``rgb``, ``depth`` and ``ob_mask`` in the forms ``FoundationPose.register`` takes.

    Returns:
        ``K`` ``(3, 3)`` float64; ``rgb`` ``(H, W, 3)`` uint8, contiguous; ``depth`` ``(H, W)``
        float32 metres, 0 where invalid; ``ob_mask`` ``(H, W)`` bool.
    """
    frame = request.context.frame
    mask = np.asarray(request.visible_mask).astype(bool)
    if mask.shape != frame.depth.shape:
        raise InputError(frame.source or frame.scene_id, f"mask {mask.shape} does not match the depth {frame.depth.shape}")
    depth = np.asarray(frame.depth, dtype=np.float32).copy()
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    if not (mask & (depth > 0)).any():
        raise InputError(frame.source or frame.scene_id, f"object {request.object_index} has no valid depth inside its mask")
    return {
        "K": frame.intrinsics.matrix.astype(np.float64),
        "rgb": np.ascontiguousarray(frame.rgb, dtype=np.uint8),
        "depth": depth,
        "ob_mask": mask,
    }


def rigid(matrix: Any) -> np.ndarray:
    """A ``(4, 4)`` pose from an estimator's output, re-orthonormalised (SVD) in float64."""
    if hasattr(matrix, "detach"):  # a torch tensor, possibly on the GPU
        matrix = matrix.detach().cpu().numpy()
    pose = np.asarray(matrix, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise RuntimeError(f"FoundationPose returned an invalid pose (shape {pose.shape})")
    u, _, vt = np.linalg.svd(pose[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        u[:, -1] *= -1
        rotation = u @ vt
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = pose[:3, 3]
    return out


@contextlib.contextmanager
def preserved_global_rng() -> Iterator[None]:
    """Restore Python's, NumPy's and torch's global generators (and cuDNN's flags) on exit:
    FoundationPose reseeds them inside ``register``."""
    python_state, numpy_state = random.getstate(), np.random.get_state()
    torch = sys.modules.get("torch")
    torch_state = torch.random.get_rng_state() if torch is not None else None
    cuda_states = torch.cuda.get_rng_state_all() if torch is not None and torch.cuda.is_available() else None
    cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark) if torch is not None else None
    try:
        yield
    finally:
        random.setstate(python_state)
        np.random.set_state(numpy_state)
        if torch is not None:
            torch.random.set_rng_state(torch_state)
            if cuda_states is not None:
                torch.cuda.set_rng_state_all(cuda_states)
            if cudnn is not None:  # saved together with torch's state
                torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = cudnn


# ---------------------------------------------------------------------------- backend


class FoundationPoseRegistrar:
    """The ``register`` stage's FoundationPose backend (see the module docstring).

    ``estimator_factory`` replaces the FoundationPose estimator (for tests, or another
    model-based estimator with the same ``register`` signature); by default the clone's
    ``FoundationPose`` is used.
    """

    def __init__(self, config: FoundationPoseConfig, estimator_factory: EstimatorFactory | None = None) -> None:
        self.config = config
        self.scoring = config.scoring()
        if estimator_factory is None:
            self._check_available()
            estimator_factory = self._foundationpose_estimator
        self.estimator_factory = estimator_factory

    def _check_available(self) -> None:
        self.config.repo_path()
        if not self.config.torch_device().startswith("cuda"):
            raise BackendUnavailable(
                f"FoundationPose runs on CUDA only; the device here is {self.config.torch_device()!r}"
            )
        require("torch", backend="register.foundationpose")

    def register(self, request: GenerationInput, mesh: trimesh.Trimesh, initial: Pose) -> Registration:
        """Pose of the metric mesh (object frame) in the camera frame; ``initial`` is unused."""
        inputs = prepare_inputs(request)
        estimator = self.estimator_factory(mesh)
        try:
            with preserved_global_rng():
                raw = estimator.register(iteration=self.config.refine_iterations, **inputs)
        finally:
            close = getattr(estimator, "close", None)
            if callable(close):
                close()
        pose = rigid(raw)
        fitness, rmse = score_pose(request.points, mesh, pose, request.context.frame.intrinsics, self.scoring)
        return Registration(pose=Pose.from_matrix(pose), fitness=fitness, rmse=rmse)

    # -- the real estimator

    def _key(self) -> tuple[Any, ...]:
        return ("register.foundationpose", str(self.config.repo_path()), self.config.torch_device())

    def release(self) -> int:
        """Drop the scorer, refiner and rasteriser from the process cache and free GPU memory."""
        key = self._key()
        return release(lambda cached: cached == key)

    def networks(self) -> tuple[ModuleType, Any, Any, Any]:
        return load_once(self._key(), self._load, f"FoundationPose scorer and refiner from {self.config.repo_path()}")

    def _load(self) -> tuple[ModuleType, Any, Any, Any]:
        import torch

        estimater = import_foundationpose(self.config.repo_path())
        with _on_device(torch, self.config.torch_device()):
            scorer = estimater.ScorePredictor()
            refiner = estimater.PoseRefinePredictor()
            glctx = estimater.dr.RasterizeCudaContext()
        return estimater, scorer, refiner, glctx

    def _foundationpose_estimator(self, mesh: trimesh.Trimesh) -> PoseEstimator:
        estimater, scorer, refiner, glctx = self.networks()
        return _ClonedEstimator(estimater, scorer, refiner, glctx, mesh, self.config.torch_device())


class _ClonedEstimator:
    """One ``FoundationPose`` estimator for one mesh, with its scratch files cleaned up."""

    def __init__(self, estimater: ModuleType, scorer: Any, refiner: Any, glctx: Any, mesh: Any, device: str) -> None:
        import torch

        self._device = device
        # FoundationPose writes debug output and a copy of the mesh; keep them out of the home folder.
        self._scratch = tempfile.mkdtemp(prefix="foundationpose-")
        with _on_device(torch, device):
            self._estimator = estimater.FoundationPose(
                model_pts=np.asarray(mesh.vertices),
                model_normals=np.asarray(mesh.vertex_normals),
                mesh=mesh,
                scorer=scorer,
                refiner=refiner,
                glctx=glctx,
                debug=0,
                debug_dir=self._scratch,
            )

    def register(self, K, rgb, depth, ob_mask, iteration):
        import torch

        with _on_device(torch, self._device):
            return self._estimator.register(K=K, rgb=rgb, depth=depth, ob_mask=ob_mask, iteration=iteration)

    def close(self) -> None:
        mesh_path = getattr(self._estimator, "mesh_path", None)
        if mesh_path:
            Path(mesh_path).unlink(missing_ok=True)  # upstream exports the mesh to /tmp and leaves it
        shutil.rmtree(self._scratch, ignore_errors=True)


def _on_device(torch: Any, device: str) -> contextlib.AbstractContextManager:
    """FoundationPose allocates on the *current* CUDA device ('cuda'); select the configured one."""
    return torch.cuda.device(torch.device(device)) if device.startswith("cuda:") else contextlib.nullcontext()


def import_foundationpose(repo: Path) -> ModuleType:
    """FoundationPose's ``estimater`` module, loaded from the clone by file location.

    ``Utils.py`` is loaded first: FoundationPose's modules import it by its top-level name, and
    importing it adds the clone to ``sys.path`` (upstream code), which its remaining imports
    (``datareader``, ``learning.*``) rely on. Import errors name what to build or install.
    """
    modules = {}
    for name in ("Utils", "estimater"):
        if name in sys.modules and Path(getattr(sys.modules[name], "__file__", "")).resolve().parent != repo.resolve():
            raise BackendUnavailable(
                f"a different module named {name!r} is already imported ({sys.modules[name].__file__}); "
                f"FoundationPose needs that name for {repo / (name + '.py')}"
            )
        if name in sys.modules:
            modules[name] = sys.modules[name]
            continue
        spec = importlib.util.spec_from_file_location(name, repo / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except ImportError as error:
            del sys.modules[name]
            raise BackendUnavailable(
                f"FoundationPose's {name}.py could not be imported: {error}. Install its dependencies and build its "
                f"extensions (see {repo / 'readme.md'}). {CLONE_HELP}"
            ) from error
        modules[name] = module
    return modules["estimater"]
