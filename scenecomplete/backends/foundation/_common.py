"""What every model-backed backend of the `foundation` profile shares.

A small API, used by every module of this package:

- :class:`TorchBackendConfig`: base config with ``device`` / ``dtype`` fields and the weights
  directories a backend needs (``weights: ClassVar[dict[str, Weights]]``). It implements
  ``uses_gpu()`` (device resolves to CUDA), ``key_version()`` (version + a digest of every
  weights directory) and ``key_params()`` (leaves out the device and the weights *paths*: the
  same weights on another machine, in another folder, give the same artifact keys).
- :func:`resolve_device` / :func:`resolve_dtype`: ``"auto"`` → CUDA when available, else CPU;
  half precision only on CUDA.
- :func:`require`: import an optional package or raise :class:`BackendUnavailable` saying what
  to install; :func:`package_check`: the same as a doctor row (importable? version).
- ``TorchBackendConfig.checks()``: what ``scenecomplete doctor`` and the run preflight check (its
  ``packages``, each ``needed_weights()`` folder with its digest, the device against
  ``gpu_need_gib``); ``needed_weights()`` and ``manual_setup`` are also what ``models fetch`` reads.
- :func:`resolve_weights`: a weights directory from the config field, ``$SCENECOMPLETE_WEIGHTS_DIR``
  or the local Hugging Face cache (offline), or :class:`BackendUnavailable` naming the field,
  the expected path and the model id to download.
- :func:`weights_digest`: a fast content digest of a weights directory.
- :func:`image_normalisation`: an image model's mean/std from its processor config.
- :func:`load_once` / :func:`release`: the per-process model cache (each model is loaded once
  per worker process, timed and logged once) and its release, which also returns freed GPU
  memory to the driver so the next stage's model fits.

Nothing here imports torch at module import time: a config can be built, validated and keyed
on a machine without torch.
"""

from __future__ import annotations

import gc
import hashlib
import importlib
import importlib.metadata
import json
import logging
import os
import re
import struct
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypeVar

from pydantic import Field

from scenecomplete.errors import BackendUnavailable, ConfigError
from scenecomplete.stages.checks import NOT_IMPORTABLE, Check, probe
from scenecomplete.stages.registry import BackendConfig

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

T = TypeVar("T")

WEIGHTS_ROOT_ENV = "SCENECOMPLETE_WEIGHTS_DIR"
"""Environment variable naming a folder that holds one sub-folder per model (see :class:`Weights`)."""

INSTALL_HINT = "pip install 'scenecomplete[foundation]'"

# ---------------------------------------------------------------------------- packages


def require(module: str, *, backend: str, hint: str = INSTALL_HINT) -> ModuleType:
    """Import ``module`` or raise :class:`BackendUnavailable` saying what to install.

    Args:
        module: dotted module name (``"transformers"``).
        backend: the backend that needs it, for the message (``"segment.grounded_sam2"``).
        hint: the install command.
    """
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise BackendUnavailable(
            f"the {backend} backend needs the {module!r} package ({error}); install it with: {hint}"
        ) from error


def package_check(module: str, *, backend: str, hint: str = INSTALL_HINT) -> Check:
    """Whether ``module`` imports here, with its version: a doctor row (``fix`` is ``hint``)."""
    try:
        imported = importlib.import_module(module)
    except ImportError as error:
        return Check("package", module, False, f"{NOT_IMPORTABLE} ({error}) for {backend}", hint)
    top = module.split(".")[0]
    version = getattr(sys.modules.get(top), "__version__", None) or getattr(imported, "__version__", None)
    if version is None:
        try:
            version = importlib.metadata.version(top)
        except importlib.metadata.PackageNotFoundError:
            version = "version unknown"
    return Check("package", module, True, str(version))


# ---------------------------------------------------------------------------- device and dtype

_DEVICE_PATTERN = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")
DType = Literal["auto", "float32", "float16", "bfloat16"]


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def resolve_device(device: str) -> str:
    """The torch device string for a config value.

    ``"auto"`` is ``"cuda"`` when a CUDA device is visible, else ``"cpu"``; ``"cpu"``, ``"mps"``,
    ``"cuda"`` and ``"cuda:N"`` are taken as given (a CUDA device that is not there is a
    :class:`BackendUnavailable`, not a silent move to the CPU).
    """
    if not _DEVICE_PATTERN.match(device):
        raise ConfigError(f"device must be 'auto', 'cpu', 'mps', 'cuda' or 'cuda:N', got {device!r}")
    if device == "auto":
        return "cuda" if _cuda_available() else "cpu"
    if device.startswith("cuda") and not _cuda_available():
        raise BackendUnavailable(
            f"device {device!r} was asked for but no CUDA device is visible (use device='auto' or 'cpu')"
        )
    return device


def resolve_dtype(dtype: str, device: str) -> torch.dtype:
    """The torch dtype for a config value on a resolved ``device``.

    ``"auto"`` is float16 on CUDA and float32 elsewhere. Half precision (float16, bfloat16) is
    refused off CUDA: CPU kernels for it are slow or missing, and a silent cast would change
    the numbers without saying so.
    """
    import torch

    if dtype == "auto":
        return torch.float16 if device.startswith("cuda") else torch.float32
    if dtype not in ("float32", "float16", "bfloat16"):
        raise ConfigError(f"dtype must be 'auto', 'float32', 'float16' or 'bfloat16', got {dtype!r}")
    if dtype != "float32" and not device.startswith("cuda"):
        raise ConfigError(
            f"dtype {dtype!r} needs a CUDA device; the device here is {device!r} (use dtype='auto' or 'float32')"
        )
    return getattr(torch, dtype)


# ---------------------------------------------------------------------------- weights


@dataclass(frozen=True)
class Weights:
    """Where one model's weights come from.

    Attributes:
        hf_id: the Hugging Face model id to download on a machine with network.
        folder: sub-folder name under ``$SCENECOMPLETE_WEIGHTS_DIR`` (default layout).
        what: a few words for messages ("Grounding DINO").
        markers: files a complete folder holds (``config.json`` for a transformers model,
            ``model_index.json`` for a diffusers pipeline); the first is looked up in the HF cache.
        how_to_get: instructions for weights not on the hub (replaces the download command);
            ``scenecomplete models fetch`` prints them instead of downloading.
        revision: the hub revision ``models fetch`` downloads (a branch, tag or commit); the
            commit it resolved to is recorded beside the files, and a lock file replays it.
        include: the files ``models fetch`` takes (glob patterns; ``a|b``: the first alternative
            that matches any file of the repository); empty: every file.
    """

    hf_id: str
    folder: str
    what: str
    markers: tuple[str, ...] = ("config.json",)
    how_to_get: str | None = None
    revision: str = "main"
    include: tuple[str, ...] = ()

    def download_command(self, target: str | os.PathLike[str]) -> str:
        if self.how_to_get:
            return self.how_to_get
        files = "".join(f" --include '{pattern.split('|')[0]}'" for pattern in self.include)
        return f"huggingface-cli download {self.hf_id}{files} --local-dir {target}"

    def complete(self, path: Path) -> bool:
        return path.is_dir() and all((path / marker).exists() for marker in self.markers)


TRANSFORMERS_FILES = ("*.json", "*.txt", "*.safetensors")
"""What ``models fetch`` takes of a transformers model repository: configs, tokenizers, safetensors
weights (not the original framework's checkpoints many repositories also hold)."""
DIFFUSERS_FILES = ("model_index.json", "*/*.json", "*/*.txt", "*/diffusion_pytorch_model.safetensors|*/diffusion_pytorch_model.bin",
                   "*/model.safetensors|*/pytorch_model.bin")
"""A diffusers pipeline repository's components, full precision, safetensors where the repository has them."""


def _hf_cache_dir() -> str | None:
    # Read at call time (not import time) so a test or a worker can point it elsewhere.
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return os.path.join(os.environ["HF_HOME"], "hub")
    return None


def _from_hf_cache(spec: Weights) -> Path | None:
    """The snapshot folder of a model in the local Hugging Face cache, without any network."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    found = try_to_load_from_cache(spec.hf_id, spec.markers[0], cache_dir=_hf_cache_dir())
    if not isinstance(found, str):
        return None
    snapshot = Path(found).parent
    return snapshot if spec.complete(snapshot) else None


def resolve_weights(config: BackendConfig, field: str) -> Path:
    """The local weights directory for ``config.<field>``.

    Looked up in order: the field's value (it must then exist), ``$SCENECOMPLETE_WEIGHTS_DIR/<folder>``,
    and the local Hugging Face cache entry of the model id (never the network). Nothing found
    is a :class:`BackendUnavailable` that names the field, the expected path and the command
    to download the weights on a machine with network.
    """
    spec: Weights = type(config).weights[field]  # type: ignore[attr-defined]
    owner = f"{type(config).__name__}.{field}"
    value = getattr(config, field)
    if value:
        path = Path(value).expanduser()
        if spec.complete(path):
            return path
        if not path.exists():
            problem = "does not exist"
        else:
            problem = "lacks " + ", ".join(m for m in spec.markers if not (path / m).exists())
        raise BackendUnavailable(
            f"{spec.what} weights: {owner} = {str(path)!r} {problem}. Get {spec.hf_id!r} there on a "
            f"machine with network: {spec.download_command(path)}"
        )
    root = os.environ.get(WEIGHTS_ROOT_ENV)
    if root:
        path = Path(root).expanduser() / spec.folder
        if spec.complete(path):
            return path
    cached = _from_hf_cache(spec)
    if cached is not None:
        return cached
    expected = f"${WEIGHTS_ROOT_ENV}/{spec.folder}" if not root else str(Path(root).expanduser() / spec.folder)
    raise BackendUnavailable(
        f"{spec.what} weights not found: set {owner} to a local folder, or put them in {expected}, or in the "
        f"Hugging Face cache. On a machine with network: {spec.download_command(expected)}"
    )


_SMALL_FILE = 1 << 20  # files up to this size are hashed whole (configs, tokenizers)
_EDGE = 1 << 16  # bytes hashed at each end of a large non-safetensors file
_digests: dict[tuple[str, tuple[tuple[str, int, int], ...]], str] = {}
_digests_lock = threading.Lock()


def weights_digest(path: str | os.PathLike[str]) -> str:
    """A 16-hex-digit digest of a weights directory's content, fast enough to call per task.

    Every file under ``path`` (hidden folders such as ``.cache`` left out) contributes its
    relative name and size, plus: its whole content when small (configs, tokenizers), the
    header of a ``.safetensors`` file (tensor names, dtypes, shapes and offsets), or the first
    and last 64 KiB of any other large file. Modification times are not hashed: copying the
    same weights to another machine must keep the artifact keys. The result is memoised per
    process on the files' (name, size, mtime), so an unchanged directory is not re-read.
    """
    root = Path(path)
    files = sorted(
        p
        for p in root.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    signature = tuple((p.relative_to(root).as_posix(), p.stat().st_size, p.stat().st_mtime_ns) for p in files)
    key = (str(root.resolve()), signature)
    with _digests_lock:
        if key in _digests:
            return _digests[key]
    digest = hashlib.sha256()
    for file, (name, size, _) in zip(files, signature, strict=True):
        digest.update(f"{name}\0{size}\0".encode())
        with open(file, "rb") as handle:
            if size <= _SMALL_FILE:
                digest.update(handle.read())
            elif name.endswith(".safetensors"):
                (length,) = struct.unpack("<Q", handle.read(8))
                digest.update(handle.read(min(length, 100 << 20)))
            else:
                digest.update(handle.read(_EDGE))
                handle.seek(size - _EDGE)
                digest.update(handle.read(_EDGE))
    value = digest.hexdigest()[:16]
    with _digests_lock:
        _digests[key] = value
    return value


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def image_normalisation(path: str | os.PathLike[str]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(mean, std)`` per RGB channel (for ``[0, 1]`` pixels) from a model folder's processor config.

    Read from ``preprocessor_config.json`` (or ``processor_config.json``); ImageNet's values
    when neither names them. For backends that pre-process images themselves.
    """
    for name in ("preprocessor_config.json", "processor_config.json"):
        file = Path(path) / name
        if file.is_file():
            document = json.loads(file.read_text())
            document = document.get("image_processor", document)
            return tuple(document.get("image_mean", IMAGENET_MEAN)), tuple(document.get("image_std", IMAGENET_STD))
    return IMAGENET_MEAN, IMAGENET_STD


# ---------------------------------------------------------------------------- config base


class TorchBackendConfig(BackendConfig):
    """Base of a backend that runs torch models from local weights.

    Subclasses declare ``weights = {"<field>": Weights(...)}`` and a ``str | None`` field of that
    name per model (the local directory; None: ``$SCENECOMPLETE_WEIGHTS_DIR`` or the HF cache).
    """

    weights: ClassVar[dict[str, Weights]] = {}
    packages: ClassVar[tuple[str, ...]] = ("torch",)
    """Modules the backend imports (checked by ``doctor``; the install hint is :data:`INSTALL_HINT`)."""
    install_hint: ClassVar[str] = INSTALL_HINT
    """How to install ``packages``."""
    manual_setup: ClassVar[tuple[str, ...]] = ()
    """Shell commands for what ``models fetch`` cannot download (a code clone); ``{dir}`` is its folder."""
    cuda_only: ClassVar[bool] = False
    """The backend's code runs on CUDA only (a CPU here is a failed device check, not a slow run)."""
    gpu_need_gib: ClassVar[float] = 2.0
    """GPU memory the backend needs, GiB, for the doctor's device check: an estimate from its models'
    parameter counts in float16 plus working memory, until scripts/gpu_smoke.py has measured it."""

    device: str = Field(
        default="auto",
        pattern=_DEVICE_PATTERN.pattern,
        description="Torch device: auto (CUDA if available), cpu, cuda, cuda:N, mps.",
    )
    dtype: DType = Field(
        default="auto",
        description="Model dtype: auto (float16 on CUDA, float32 elsewhere), float32, float16, bfloat16.",
    )

    def torch_device(self) -> str:
        """The resolved device string (see :func:`resolve_device`)."""
        return resolve_device(self.device)

    def torch_dtype(self) -> torch.dtype:
        """The resolved dtype on the resolved device (see :func:`resolve_dtype`)."""
        return resolve_dtype(self.dtype, self.torch_device())

    def weights_path(self, field: str) -> Path:
        """The local directory of one model's weights (see :func:`resolve_weights`)."""
        return resolve_weights(self, field)

    def uses_gpu(self) -> bool:
        # Decided where tasks are submitted, which may have no GPU while the workers do: so
        # "auto" counts as a GPU user and is metered by the gpu concurrency limit.
        return self.device != "cpu" and (self.device == "auto" or self.torch_device().startswith("cuda"))

    def key_version(self) -> str:
        """``version`` plus ``+<field>.<digest>`` per weights directory, so new weights re-key.

        Raises :class:`BackendUnavailable` when weights are missing: a key computed without
        them would name results this machine can never produce.
        """
        parts = [self.version]
        for field in sorted(self.weights):
            parts.append(f"{field}.{weights_digest(self.weights_path(field))}")
        return "+".join(parts)

    def key_params(self) -> dict[str, Any]:
        # The device is where, not what (float16 vs float32 is in ``dtype``, which stays); the
        # weights are keyed by content in key_version, not by the folder they sit in.
        params = super().key_params()
        for name in ("device", *self.weights):
            params.pop(name, None)
        return params


    # -- what ``scenecomplete doctor`` and the run preflight check

    def needed_weights(self) -> dict[str, Weights]:
        """The weights folders this configuration reads, by field (all of ``weights`` by default)."""
        return dict(self.weights)

    def checks(self) -> list[Check]:
        """One check per package, per weights folder, and one for the device (see ``stages.checks``)."""
        backend = f"{self.stage}.{self.name}"
        found = [package_check(module, backend=backend, hint=self.install_hint) for module in self.packages]
        found += [self._weights_check(field, spec) for field, spec in self.needed_weights().items()]
        return [*found, probe("device", "device", self._device_found)]

    def _weights_check(self, field: str, spec: Weights) -> Check:
        def found() -> str:
            path = self.weights_path(field)
            return f"{path} (digest {weights_digest(path)})"

        return probe("weights", f"{spec.what} ({field})", found)

    def _device_found(self) -> str:
        device = self.torch_device()
        if not device.startswith("cuda"):
            if self.cuda_only:
                raise BackendUnavailable(
                    f"{self.stage}.{self.name} runs on CUDA only and no CUDA device is visible here (device {self.device!r});"
                    " run it on a machine with an NVIDIA GPU and a CUDA build of torch"
                )
            return f"{device} (no CUDA device visible: runs, slowly)" if self.device == "auto" else device
        import torch

        index = torch.device(device).index or 0
        free, total = (value / 2**30 for value in torch.cuda.mem_get_info(index))
        if free < self.gpu_need_gib:
            raise BackendUnavailable(
                f"{device} has {free:.1f} GiB free of {total:.1f} GiB; {self.stage}.{self.name} needs about"
                f" {self.gpu_need_gib:.0f} GiB: stop what else runs on it, or choose another device ({self.stage}.device)"
            )
        return f"{device} ({torch.cuda.get_device_name(index)}): {free:.1f} of {total:.1f} GiB free, needs ~{self.gpu_need_gib:.0f}"


def find_local_dir(
    value: str | None, *, owner: str, folder: str, markers: tuple[str, ...], what: str, how_to_get: str
) -> Path:
    """A local model folder holding every file in ``markers``: the field's value, else
    ``$SCENECOMPLETE_WEIGHTS_DIR/<folder>``. Missing is a :class:`BackendUnavailable` that names
    the field, the expected place, the missing files and how to get them.

    For folders that are not Hugging Face model folders (a diffusers pipeline, a checkpoint
    folder, a code clone), which :func:`resolve_weights` cannot look up in the hub cache.
    """
    root = os.environ.get(WEIGHTS_ROOT_ENV)
    if value:
        path = Path(value).expanduser()
        where = f"{owner} = {str(path)!r}"
    elif root:
        path = Path(root).expanduser() / folder
        where = f"{path} (${WEIGHTS_ROOT_ENV}/{folder}; set {owner} to use another folder)"
    else:
        raise BackendUnavailable(
            f"{what} not found: set {owner} to its folder, or ${WEIGHTS_ROOT_ENV} to a folder holding {folder}/. {how_to_get}"
        )
    if not path.is_dir():
        raise BackendUnavailable(f"{what}: {where} does not exist. {how_to_get}")
    missing = [marker for marker in markers if not (path / marker).exists()]
    if missing:
        raise BackendUnavailable(f"{what}: {where} lacks {', '.join(missing)}. {how_to_get}")
    return path


# ---------------------------------------------------------------------------- model cache

_models: "OrderedDict[Hashable, Any]" = OrderedDict()  # least recently used first
_loading: dict[Hashable, threading.Lock] = {}
_models_lock = threading.Lock()

GPU_RESERVE_ENV = "SCENECOMPLETE_GPU_RESERVE_FRACTION"
DEFAULT_GPU_RESERVE = 0.35
"""Before a model loads onto a GPU with less than this fraction of its memory free, the least
recently used models are released: one worker can run every stage without holding every model."""


def _make_room_on_gpu() -> None:
    torch = sys.modules.get("torch")
    if torch is None or not torch.cuda.is_available():
        return
    reserve = float(os.environ.get(GPU_RESERVE_ENV, DEFAULT_GPU_RESERVE))
    while True:
        free, total = torch.cuda.mem_get_info()
        with _models_lock:
            if free >= reserve * total or not _models:
                return
            key, _ = _models.popitem(last=False)
        log.info("GPU %.0f%% free: releasing %s to make room", 100 * free / total, key)
        empty_device_cache()


def load_once(key: Hashable, loader: Callable[[], T], what: str) -> T:
    """The model for ``key``, loaded by ``loader()`` the first time in this process.

    Loading is timed and logged once (at INFO). Threads asking for the same key wait for the
    one load; different keys load in parallel. A key should hold everything that changes the
    loaded object: ``("grounding-dino", str(path), device, str(dtype))``.
    """
    with _models_lock:
        if key in _models:
            _models.move_to_end(key)
            return _models[key]
        lock = _loading.setdefault(key, threading.Lock())
    with lock:
        with _models_lock:
            if key in _models:
                return _models[key]
        _make_room_on_gpu()
        started = time.perf_counter()
        model = loader()
        log.info("loaded %s in %.1f s", what, time.perf_counter() - started)
        with _models_lock:
            _models[key] = model
            _loading.pop(key, None)
        return model


def loaded_keys() -> list[Hashable]:
    """Keys of the models held by this process (for tests and diagnostics)."""
    with _models_lock:
        return list(_models)


def release(match: Callable[[Hashable], bool] | None = None) -> int:
    """Drop cached models (all, or those whose key ``match`` accepts) and free device memory.

    Call between stages when one worker runs several models that do not fit the GPU together.
    Returns the number of models dropped. Callers must not hold references to the dropped
    models, or their memory cannot be freed.
    """
    with _models_lock:
        doomed = [key for key in _models if match is None or match(key)]
        for key in doomed:
            del _models[key]
    empty_device_cache()
    if doomed:
        log.info("released %d model(s)", len(doomed))
    return len(doomed)


def empty_device_cache() -> None:
    """Collect garbage and return the CUDA caching allocator's free blocks to the driver."""
    gc.collect()
    torch = sys.modules.get("torch")  # never import torch just to find nothing to free
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()
