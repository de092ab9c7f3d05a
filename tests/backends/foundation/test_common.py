"""Shared helpers of the foundation backends: device/dtype, packages, weights, the model cache."""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from typing import ClassVar

import pytest

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation._common import (
    TorchBackendConfig,
    Weights,
    image_normalisation,
    load_once,
    loaded_keys,
    release,
    require,
    resolve_device,
    resolve_dtype,
    resolve_weights,
    weights_digest,
)
from scenecomplete.errors import BackendUnavailable, ConfigError


class ToyConfig(TorchBackendConfig):
    """A weights-backed config as a backend would declare it."""

    stage: ClassVar[str] = "scale"
    name: ClassVar[str] = "toy"
    version: ClassVar[str] = "3"
    weights: ClassVar[dict[str, Weights]] = {"model_dir": Weights("org/toy-model", "toy-model", "Toy")}

    model_dir: str | None = None
    strength: float = 1.0


def model_folder(path, *, weights: bytes = b"\x00" * 64):
    """A Hugging Face-style model folder: config.json and a safetensors file."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps({"model_type": "toy"}))
    header = json.dumps(
        {"w": {"dtype": "F32", "shape": [len(weights) // 4], "data_offsets": [0, len(weights)]}}
    ).encode()
    (path / "model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + weights)
    return path


# ---------------------------------------------------------------------------- device and dtype


def test_auto_device_is_the_cpu_without_cuda():
    torch = pytest.importorskip("torch")
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == "cpu"


def test_bad_device_names_are_config_errors():
    with pytest.raises(ConfigError, match="device must be"):
        resolve_device("gpu0")
    with pytest.raises(ValueError):
        ToyConfig(device="gpu0")


def test_asking_for_cuda_without_one_is_a_clear_error():
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(BackendUnavailable, match="no CUDA device"):
        resolve_device("cuda:0")


def test_half_precision_only_on_cuda():
    torch = pytest.importorskip("torch")
    assert resolve_dtype("auto", "cpu") is torch.float32
    assert resolve_dtype("auto", "cuda") is torch.float16
    assert resolve_dtype("bfloat16", "cuda:1") is torch.bfloat16
    with pytest.raises(ConfigError, match="needs a CUDA device"):
        resolve_dtype("float16", "cpu")


def test_uses_gpu_follows_the_resolved_device():
    assert not ToyConfig(device="cpu").uses_gpu()


# ---------------------------------------------------------------------------- packages


def test_missing_package_says_what_to_install():
    with pytest.raises(
        BackendUnavailable, match=r"segment.x.*'no_such_package_xyz'.*pip install 'scenecomplete\[foundation\]'"
    ):
        require("no_such_package_xyz", backend="segment.x")
    assert require("json", backend="segment.x") is json


# ---------------------------------------------------------------------------- weights


def test_configured_folder_wins(tmp_path, no_weights_anywhere):
    folder = model_folder(tmp_path / "mine")
    assert resolve_weights(ToyConfig(model_dir=str(folder)), "model_dir") == folder


def test_configured_folder_that_is_missing_or_not_a_model(tmp_path, no_weights_anywhere):
    with pytest.raises(BackendUnavailable, match=r"ToyConfig.model_dir = .*nowhere.* does not exist.*org/toy-model"):
        resolve_weights(ToyConfig(model_dir=str(tmp_path / "nowhere")), "model_dir")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BackendUnavailable, match="lacks config.json"):
        resolve_weights(ToyConfig(model_dir=str(tmp_path / "empty")), "model_dir")


def test_weights_root_then_hf_cache(tmp_path, monkeypatch, no_weights_anywhere):
    with pytest.raises(
        BackendUnavailable, match=r"\$SCENECOMPLETE_WEIGHTS_DIR/toy-model.*huggingface-cli download org/toy-model"
    ):
        resolve_weights(ToyConfig(), "model_dir")
    # The Hugging Face cache layout: refs/main names the snapshot.
    cache = tmp_path / "empty-hf-cache" / "models--org--toy-model"
    snapshot = model_folder(cache / "snapshots" / "abc123")
    (cache / "refs").mkdir()
    (cache / "refs" / "main").write_text("abc123")
    assert resolve_weights(ToyConfig(), "model_dir") == snapshot
    root = tmp_path / "weights"
    model_folder(root / "toy-model")
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(root))
    assert resolve_weights(ToyConfig(), "model_dir") == root / "toy-model"


def test_other_folder_kinds_declare_their_markers(tmp_path, no_weights_anywhere):
    class PipelineConfig(ToyConfig):
        weights: ClassVar[dict[str, Weights]] = {
            "model_dir": Weights("org/pipe", "pipe", "Pipe", markers=("model_index.json",), how_to_get="see the README")
        }

    folder = tmp_path / "pipe"
    folder.mkdir()
    with pytest.raises(BackendUnavailable, match="lacks model_index.json.*see the README"):
        resolve_weights(PipelineConfig(model_dir=str(folder)), "model_dir")
    (folder / "model_index.json").write_text("{}")
    assert resolve_weights(PipelineConfig(model_dir=str(folder)), "model_dir") == folder


def test_digest_follows_content_not_timestamps(tmp_path):
    folder = model_folder(tmp_path / "m")
    first = weights_digest(folder)
    assert len(first) == 16 and weights_digest(folder) == first
    later = time.time() + 100
    os.utime(folder / "model.safetensors", (later, later))
    assert weights_digest(folder) == first  # a copy elsewhere keeps the keys
    (folder / ".cache").mkdir()
    (folder / ".cache" / "download.lock").write_text("x")
    assert weights_digest(folder) == first  # huggingface-cli's bookkeeping is not the model
    model_folder(folder, weights=b"\x01" * 64)
    assert weights_digest(folder) != first


def test_key_version_and_params(tmp_path):
    folder = model_folder(tmp_path / "m")
    config = ToyConfig(model_dir=str(folder), device="cpu", strength=2.0)
    assert config.key_version() == f"3+model_dir.{weights_digest(folder)}"
    assert config.key_params() == {"dtype": "auto", "strength": 2.0}
    moved = model_folder(tmp_path / "elsewhere")
    assert ToyConfig(model_dir=str(moved)).key_version() == config.key_version()


def test_image_normalisation_from_the_processor_config(tmp_path):
    assert image_normalisation(tmp_path) == (_common.IMAGENET_MEAN, _common.IMAGENET_STD)
    (tmp_path / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.5] * 3, "image_std": [0.25] * 3}))
    assert image_normalisation(tmp_path) == ((0.5,) * 3, (0.25,) * 3)


# ---------------------------------------------------------------------------- model cache


def test_load_once_loads_once_across_threads_and_release_drops():
    calls = []

    def loader():
        calls.append(1)
        time.sleep(0.05)
        return object()

    key = ("toy", "test_load_once")
    results = []
    threads = [threading.Thread(target=lambda: results.append(load_once(key, loader, "toy"))) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(calls) == 1 and all(r is results[0] for r in results)
    assert key in loaded_keys()
    assert release(lambda k: k == key) == 1
    assert key not in loaded_keys()
    load_once(key, loader, "toy")
    assert len(calls) == 2
    release(lambda k: k == key)


def test_load_is_logged_once(caplog):
    key = ("toy", "logged")
    with caplog.at_level("INFO", logger=_common.__name__):
        load_once(key, object, "the toy model")
        load_once(key, object, "the toy model")
    assert caplog.text.count("loaded the toy model") == 1
    release(lambda k: k == key)


def test_auto_device_is_metered_as_a_gpu_user():
    """Tasks are tagged where they are submitted, possibly a machine without a GPU."""
    from scenecomplete.backends.foundation.grounded_sam import GroundedSam2Config

    assert GroundedSam2Config(device="auto").uses_gpu()
    assert not GroundedSam2Config(device="cpu").uses_gpu()
