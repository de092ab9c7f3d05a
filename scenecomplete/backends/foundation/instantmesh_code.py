"""InstantMesh's code and checkpoints, loaded from the user's clone (it is not on PyPI)."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

from scenecomplete.errors import BackendUnavailable

INSTANTMESH_CLONE = (
    "InstantMesh is not on PyPI: `git clone https://github.com/TencentARC/InstantMesh` and set "
    "InstantMeshConfig.repo_dir to the clone. Install the packages its model code imports (not its "
    "requirements.txt wholesale, which pins old diffusers/transformers): omegaconf einops PyMCubes xatlas "
    "plyfile, and nvdiffrast (pip install git+https://github.com/NVlabs/nvdiffrast, needs CUDA)"
)


def file_digest(path: Path) -> str:
    """16-hex-digit SHA-256 of one small file (a model config)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def import_instantmesh(repo: Path) -> ModuleType:
    """InstantMesh's ``src`` package, imported from the clone at ``repo``.

    InstantMesh's code imports itself as the top-level package ``src`` (``src.models...``,
    ``instantiate_from_config("src.models.lrm_mesh.InstantMesh")``), so it is registered under
    that name, from its file location, without touching ``sys.path``. A different ``src``
    already imported is an error rather than a silent mix. A failing import (a dependency of
    InstantMesh missing) leaves nothing registered.
    """
    package_dir = (repo / "src").resolve()
    existing = sys.modules.get("src")
    if existing is not None:
        where = Path(getattr(existing, "__file__", "") or "").resolve().parent
        if where != package_dir:
            raise BackendUnavailable(
                f"a different top-level package named 'src' is already imported (from {where}); InstantMesh's code "
                f"needs that name for {package_dir}. Run InstantMesh in a process that does not import the other one."
            )
        return existing
    spec = importlib.util.spec_from_file_location(
        "src", package_dir / "__init__.py", submodule_search_locations=[str(package_dir)]
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["src"] = module
    try:
        spec.loader.exec_module(module)
        for name in ("src.utils.train_util", "src.utils.camera_util", "src.models.lrm_mesh"):
            importlib.import_module(name)
    except ImportError as error:
        for name in [n for n in sys.modules if n == "src" or n.startswith("src.")]:
            del sys.modules[name]
        raise BackendUnavailable(f"InstantMesh's code in {repo} could not be imported: {error}. {INSTANTMESH_CLONE}") from error
    return module


def torch_load(path: Path, allow_pickle: bool) -> Any:
    import pickle

    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if not allow_pickle:
            raise BackendUnavailable(
                f"{path} holds more than tensors and would need full unpickling, which runs code from the file; "
                "if you trust it, set allow_pickle_checkpoints=True"
            ) from error
        return torch.load(path, map_location="cpu", weights_only=False)
