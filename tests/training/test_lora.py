"""The inpainting adaptation recipe: the YCB training-set generator, one LoRA training step on
a tiny random inpainting pipeline, and the saved adapter loaded back by the inpaint backend."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.inpaint import (
    LORA_WEIGHT_NAME,
    DiffusionInpaintConfig,
    load_pipeline,
)
from scenecomplete.errors import InputError
from scenecomplete.training.lora_data import (
    brush_stroke_mask,
    generate_lora_dataset,
    occluder_mask,
    read_metadata,
)
from scenecomplete.training.lora_data import main as lora_data_main
from scenecomplete.training.lora_train import (
    LoraTrainingSettings,
    train_lora,
)
from scenecomplete.training.lora_train import main as lora_train_main
from scripts.gpu_smoke import random_inpainting_pipeline

OBJECTS = ["025_mug", "003_cracker_box"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return generate_lora_dataset(tmp_path_factory.mktemp("lora") / "data", count=3, size=32, seed=4, objects=OBJECTS)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return random_inpainting_pipeline(tmp_path_factory.mktemp("sd") / "pipe", tiny=True)


# ---------------------------------------------------------------------------- data


class TestMasks:
    def test_brush_strokes_start_on_the_given_points(self):
        rng = np.random.default_rng(0)
        mask = brush_stroke_mask((64, 64), rng, starts=np.array([[10, 50]]), strokes=(1, 1))
        assert mask.shape == (64, 64) and mask.dtype == bool
        assert mask[50, 10] and 0 < mask.mean() < 1

    def test_occluder_overlaps_the_outline(self):
        rng = np.random.default_rng(1)
        obj = np.zeros((64, 64), bool)
        obj[20:40, 20:40] = True
        for _ in range(5):
            occluder = occluder_mask(obj, rng)
            assert (occluder & obj).any() and (occluder & ~obj).any()


class TestDataset:
    def test_writes_the_samples(self, dataset):
        records = read_metadata(dataset)
        assert len(records) == 3
        for record in records:
            image = np.asarray(Image.open(dataset / record["file_name"]))
            mask = np.asarray(Image.open(dataset / record["mask"]))
            masked = np.asarray(Image.open(dataset / record["masked_image"]))
            assert image.shape == (32, 32, 3) and image.dtype == np.uint8
            assert mask.shape == (32, 32) and set(np.unique(mask)) <= {0, 255} and (mask == 255).any()
            assert masked.shape == (32, 32, 3) and np.all(masked[mask == 255] == 0)
            assert np.array_equal(masked[mask == 0], image[mask == 0])
            assert (image < 250).any(axis=-1).any() and np.all(image[0, 0] == 255)  # an object on white
            assert record["object"] in OBJECTS
            assert record["caption"] == f"a photo of a {record['colour']} {record['object'][4:].replace('_', ' ')}, white background"
            pose = np.asarray(record["camera_from_mesh"])
            assert pose.shape == (4, 4) and pose[2, 3] > 0
        params = json.loads((dataset / "dataset.json").read_text())
        assert params["count"] == 3 and params["objects"] == OBJECTS

    def test_same_seed_same_files(self, dataset, tmp_path):
        again = generate_lora_dataset(tmp_path / "again", count=3, size=32, seed=4, objects=OBJECTS)
        for name in ("images/000002.png", "masks/000002.png", "metadata.jsonl"):
            assert (again / name).read_bytes() == (dataset / name).read_bytes()

    def test_unknown_object(self, tmp_path):
        with pytest.raises(InputError, match="not YCB model names"):
            generate_lora_dataset(tmp_path, count=1, objects=["999_unicorn"])

    def test_command_line(self, tmp_path):
        lora_data_main(["--out", str(tmp_path / "cli"), "--count", "1", "--size", "24", "--objects", "025_mug"])
        assert len(read_metadata(tmp_path / "cli")) == 1

    def test_missing_metadata(self, tmp_path):
        with pytest.raises(InputError, match="metadata.jsonl"):
            read_metadata(tmp_path)


# ---------------------------------------------------------------------------- training


def _lora_tensors(folder):
    from safetensors.torch import load_file

    return load_file(str(folder / LORA_WEIGHT_NAME))


class TestTraining:
    @pytest.fixture(scope="class")
    def adapter(self, dataset, base, tmp_path_factory):
        out = tmp_path_factory.mktemp("adapter")
        settings = LoraTrainingSettings(steps=1, batch_size=2, rank=4, alpha=8.0, learning_rate=0.05, device="cpu")
        return train_lora(dataset, base, out, settings)

    def test_one_step_changes_the_lora_weights(self, adapter):
        assert len(adapter.losses) == 1 and np.isfinite(adapter.losses[0])
        tensors = _lora_tensors(adapter.out)
        ups = [v for k, v in tensors.items() if "lora.up" in k or "lora_B" in k]
        downs = [v for k, v in tensors.items() if "lora.down" in k or "lora_A" in k]
        assert ups and len(ups) == len(downs)
        # The up (B) matrices start at zero: one step of AdamW moved every one of them.
        assert all(float(v.abs().max()) > 0 for v in ups)
        assert all(v.shape[0] == 4 for v in downs)  # rank 4
        record = json.loads((adapter.out / "training.json").read_text())
        assert record["samples"] == 3 and record["losses"] == adapter.losses

    def test_adapter_loads_into_the_inpaint_backend(self, adapter, base):
        plain = DiffusionInpaintConfig(model_dir=str(base), device="cpu", resolution=32, steps=2)
        adapted = plain.model_copy(update={"lora_dir": str(adapter.out)})
        adapted.build()  # the set-up checks accept the folder
        pipe = load_pipeline(adapted)
        assert "scenecomplete" in pipe.get_active_adapters()
        # Rank and alpha come back from the adapter metadata (scale alpha / rank = 2).
        layer = next(m for n, m in pipe.unet.named_modules() if n.endswith("attn1.to_q"))
        assert layer.r["scenecomplete"] == 4 and layer.scaling["scenecomplete"] == pytest.approx(2.0)
        assert adapted.key_version() != plain.key_version() and "+lora." in adapted.key_version()
        image = np.full((32, 32, 3), 255, np.uint8)
        image[8:24, 8:20] = (200, 30, 30)
        mask = np.zeros((32, 32), bool)
        mask[8:24, 16:28] = True
        without = plain.build().paint(image, mask, "a photo of a red box, white background", seed=0)
        with_lora = adapted.build().paint(image, mask, "a photo of a red box, white background", seed=0)
        assert with_lora.shape == without.shape == (32, 32, 3)
        assert not np.array_equal(with_lora, without)
        _common.release(lambda key: key[0] == "inpaint.diffusion")

    def test_base_must_be_an_inpainting_model(self, dataset, tmp_path):
        (tmp_path / "unet").mkdir()
        (tmp_path / "model_index.json").write_text("{}")
        (tmp_path / "unet" / "config.json").write_text(json.dumps({"in_channels": 4}))
        with pytest.raises(InputError, match="9 channels"):
            train_lora(dataset, tmp_path, tmp_path / "out", LoraTrainingSettings(steps=1, device="cpu"))

    def test_command_line(self, dataset, base, tmp_path):
        lora_train_main(
            ["--data", str(dataset), "--base", str(base), "--out", str(tmp_path), "--steps", "1", "--batch-size", "1"]
            + ["--rank", "2", "--device", "cpu"]
        )
        assert (tmp_path / LORA_WEIGHT_NAME).is_file()
