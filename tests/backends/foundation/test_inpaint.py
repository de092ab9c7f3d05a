"""The diffusion inpainter: input fitting, amodal mask extraction, set-up errors, and a tiny
random Stable Diffusion inpainting pipeline run through the real loading code on CPU."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scenecomplete.backends.foundation import _common
from scenecomplete.backends.foundation.inpaint import (
    DiffusionInpaintConfig,
    DiffusionInpainter,
    amodal_mask_from_painted,
    dilate_mask,
    fit_to_square,
    object_prompt,
    unfit_from_square,
)
from scenecomplete.errors import BackendUnavailable
from scenecomplete.model import CameraIntrinsics, ObjectPrompt, RGBDFrame
from scenecomplete.stages.contracts import Inpainter, SceneContext
from scenecomplete.stages.shared import inpainting_input
from scripts.gpu_smoke import random_inpainting_pipeline

H, W = 60, 80
DISC_CENTRE, DISC_RADIUS = (30, 30), 14  # (x, y), pixels
RED, BLUE = (200, 30, 30), (30, 30, 200)


def _disc() -> np.ndarray:
    disc = np.zeros((H, W), np.uint8)
    cv2.circle(disc, DISC_CENTRE, DISC_RADIUS, 1, -1)
    return disc.astype(bool)


def _scene() -> tuple[SceneContext, np.ndarray]:
    """A red disc (object 0) whose right part is hidden by a blue bar (object 1) in front of it."""
    disc = _disc()
    bar = np.zeros((H, W), bool)
    bar[5:55, 34:50] = True
    rgb = np.full((H, W, 3), 120, np.uint8)
    rgb[disc] = RED
    rgb[bar] = BLUE
    depth = np.full((H, W), 1.0, np.float32)
    depth[bar] = 0.8
    intrinsics = CameraIntrinsics(fx=70.0, fy=70.0, cx=W / 2 - 0.5, cy=H / 2 - 0.5, width=W, height=H)
    frame = RGBDFrame("scene", rgb, depth, intrinsics)
    masks = np.stack([disc & ~bar, bar])
    return SceneContext(frame=frame, table_plane=None, masks=masks), disc


@pytest.fixture(scope="module")
def tiny_pipeline(tmp_path_factory) -> str:
    return str(random_inpainting_pipeline(tmp_path_factory.mktemp("sd") / "pipe", tiny=True))


# ---------------------------------------------------------------------------- pure steps


class TestFitToSquare:
    def test_shapes_and_padding(self):
        image = np.zeros((10, 20, 3), np.uint8)
        mask = np.ones((10, 20), bool)
        square, square_mask, placement = fit_to_square(image, mask, 32)
        assert square.shape == (32, 32, 3) and square_mask.shape == (32, 32)
        assert (placement.height, placement.width) == (16, 32)  # aspect kept
        assert np.all(square[: placement.top] == 255)  # white padding above
        assert not square_mask[: placement.top].any() and square_mask[placement.top : placement.top + 16].all()

    def test_round_trip(self):
        ys, xs = np.mgrid[0:24, 0:36]
        image = np.stack([xs * 7, ys * 10, xs * 3 + ys * 4], axis=-1).astype(np.uint8)  # smooth ramps
        square, _, placement = fit_to_square(image, np.zeros(image.shape[:2], bool), 72)
        back = unfit_from_square(square, placement)
        assert back.shape == image.shape
        error = np.abs(back.astype(int) - image.astype(int))
        assert error.max() <= 3

    def test_bool_round_trip_is_nearest(self):
        mask = np.zeros((20, 30), bool)
        mask[5:15, 10:20] = True
        _, square_mask, placement = fit_to_square(np.zeros((20, 30, 3), np.uint8), mask, 60)
        assert np.array_equal(unfit_from_square(square_mask, placement), mask)


class TestDilateMask:
    def test_grows_by_radius(self):
        mask = np.zeros((21, 21), bool)
        mask[10, 10] = True
        grown = dilate_mask(mask, 3)
        assert grown[10, 13] and not grown[10, 14] and grown.sum() > 20

    def test_zero_radius_is_identity(self):
        mask = np.eye(5, dtype=bool)
        assert np.array_equal(dilate_mask(mask, 0), mask)


class TestAmodalMaskFromPainted:
    def test_keeps_connected_paint_and_drops_blobs(self):
        disc = _disc()
        visible = disc.copy()
        visible[:, 34:] = False
        region = np.zeros((H, W), bool)
        region[:, 34:] = True
        painted = np.full((H, W, 3), 255, np.uint8)
        painted[disc] = RED
        painted[2:6, 70:76] = BLUE  # a separate blob the model drew in the region
        amodal = amodal_mask_from_painted(painted, visible, region)
        assert np.all(amodal[visible])
        assert np.array_equal(amodal, disc)  # the blob is not the object
        assert not amodal[2:6, 70:76].any()

    def test_paint_outside_the_region_is_ignored(self):
        visible = np.zeros((10, 10), bool)
        visible[4:6, 4:6] = True
        painted = np.zeros((10, 10, 3), np.uint8)  # everything dark
        amodal = amodal_mask_from_painted(painted, visible, np.zeros((10, 10), bool))
        assert np.array_equal(amodal, visible)

    def test_near_white_is_background(self):
        visible = np.zeros((10, 10), bool)
        visible[4:6, 4:6] = True
        painted = np.full((10, 10, 3), 240, np.uint8)
        amodal = amodal_mask_from_painted(painted, visible, np.ones((10, 10), bool), white_threshold=30)
        assert np.array_equal(amodal, visible)


class TestObjectPrompt:
    def test_default_without_prompts(self):
        context, _ = _scene()
        assert object_prompt(context, 0, "object") == "object"

    def test_uses_context_prompts_when_present(self):
        context, _ = _scene()
        rich = SceneContext(
            context.frame, None, context.masks, prompts=(ObjectPrompt(text="red disc"), ObjectPrompt(text="blue bar"))
        )
        assert object_prompt(rich, 0, "object") == "red disc"
        assert object_prompt(rich, 1, "object") == "blue bar"


# ---------------------------------------------------------------------------- set-up errors


class TestSetUpErrors:
    def test_missing_model_folder_names_the_field(self, tmp_path):
        with pytest.raises(BackendUnavailable, match=r"DiffusionInpaintConfig\.model_dir.*does not exist.*huggingface-cli"):
            DiffusionInpaintConfig(model_dir=str(tmp_path / "absent")).build()

    def test_folder_without_model_index(self, tmp_path):
        with pytest.raises(BackendUnavailable, match="lacks model_index.json"):
            DiffusionInpaintConfig(model_dir=str(tmp_path)).build()

    def test_nothing_configured_names_the_weights_root(self, monkeypatch):
        monkeypatch.delenv(_common.WEIGHTS_ROOT_ENV, raising=False)
        with pytest.raises(BackendUnavailable, match="SCENECOMPLETE_WEIGHTS_DIR"):
            DiffusionInpaintConfig().build()

    def test_weights_root_layout(self, monkeypatch, tmp_path, tiny_pipeline):
        (tmp_path / "sd2-inpainting").symlink_to(tiny_pipeline)
        monkeypatch.setenv(_common.WEIGHTS_ROOT_ENV, str(tmp_path))
        assert DiffusionInpaintConfig().weights_path("model_dir") == tmp_path / "sd2-inpainting"

    def test_brushnet_without_its_pipeline(self, tiny_pipeline, tmp_path):
        config = DiffusionInpaintConfig(architecture="brushnet", model_dir=tiny_pipeline, brushnet_dir=str(tmp_path))
        with pytest.raises(BackendUnavailable, match=r"BrushNet.*pip install -e"):
            config.build()

    def test_lora_folder_without_adapter(self, tiny_pipeline, tmp_path):
        with pytest.raises(BackendUnavailable, match=r"pytorch_lora_weights\.safetensors.*lora_train"):
            DiffusionInpaintConfig(model_dir=tiny_pipeline, lora_dir=str(tmp_path)).build()

    def test_prompt_template_needs_placeholder(self):
        with pytest.raises(ValueError, match="prompt"):
            DiffusionInpaintConfig(prompt_template="a photo")


# ---------------------------------------------------------------------------- the stage around the model


class _Painter(DiffusionInpainter):
    """Stands in for the model: paints the whole red disc, wherever it is allowed to paint."""

    calls: list

    def paint(self, image, mask, prompt, seed):
        self.calls = [*getattr(self, "calls", []), (image.shape, prompt, seed)]
        # Where the true disc lands in the model's square (same crop and fitting as the backend).
        context, disc = _scene()
        crop = inpainting_input(context.frame.rgb, context.masks, 0, margin=self.config.margin).crop
        x0, y0, x1, y1 = crop
        _, target, _ = fit_to_square(np.zeros((y1 - y0, x1 - x0, 3), np.uint8), disc[y0:y1, x0:x1], image.shape[0])
        painted = image.copy()
        painted[mask & target] = RED
        return painted


class TestInpaintStage:
    def test_completes_the_hidden_part(self, tiny_pipeline):
        context, disc = _scene()
        painter = _Painter(DiffusionInpaintConfig(model_dir=tiny_pipeline, resolution=64))
        view = painter.inpaint(context, 0, seed=3)
        visible = context.masks[0]
        assert view.mask.shape == (H, W) and view.mask.dtype == bool
        assert view.rgb.shape == (H, W, 3) and view.rgb.dtype == np.uint8
        assert np.all(view.mask[visible])
        # Completion reaches as far as the enlarged box of the visible part (the paper's input).
        x0, y0, x1, y1 = view.crop
        in_box = np.zeros_like(disc)
        in_box[y0:y1, x0:x1] = True
        expected = disc & in_box
        iou = (view.mask & expected).sum() / (view.mask | expected).sum()
        assert iou > 0.95, iou
        assert view.mask.sum() > visible.sum() * 1.2
        assert np.all(view.rgb[~view.mask] == 255)
        assert np.array_equal(view.rgb[visible], context.frame.rgb[visible])  # seen pixels are kept
        assert not view.mask[:y0].any() and not view.mask[:, :x0].any()
        assert painter.calls == [((64, 64, 3), "a photo of a object, white background", 3)]

    def test_nothing_hidden_skips_the_model(self, tiny_pipeline):
        scene, _ = _scene()
        alone = SceneContext(frame=scene.frame, table_plane=None, masks=scene.masks[:1])  # no other object
        painter = _Painter(DiffusionInpaintConfig(model_dir=tiny_pipeline))
        view = painter.inpaint(alone, 0, seed=0)
        assert np.array_equal(view.mask, alone.masks[0])
        assert not getattr(painter, "calls", [])


# ---------------------------------------------------------------------------- the tiny real model


class TestTinyPipeline:
    def test_runs_deterministically_per_seed(self, tiny_pipeline, test_device):
        config = DiffusionInpaintConfig(model_dir=tiny_pipeline, resolution=32, steps=2, device=test_device)
        inpainter = config.build()
        assert isinstance(inpainter, Inpainter)
        context, _ = _scene()
        first = inpainter.inpaint(context, 0, seed=1)
        again = config.build().inpaint(context, 0, seed=1)
        other = inpainter.inpaint(context, 0, seed=2)
        visible, bar = context.masks
        assert np.array_equal(first.rgb, again.rgb) and np.array_equal(first.mask, again.mask)
        assert not np.array_equal(first.rgb, other.rgb)
        assert np.all(first.mask[visible])
        # Painted pixels only where the occluder was (plus the dilation ring).
        reach = dilate_mask(bar, 8) | visible  # 4 model pixels are about 5 frame pixels here
        assert np.all(reach[first.mask])
        # The model is loaded once per process, whatever the number of backend objects.
        keys = [k for k in _common.loaded_keys() if k[0] == "inpaint.diffusion" and k[2] == tiny_pipeline]
        assert len(keys) == 1
        assert inpainter.release() == 1

    def test_config_keys(self, tiny_pipeline):
        config = DiffusionInpaintConfig(model_dir=tiny_pipeline, device="cpu")
        assert not config.uses_gpu()
        assert config.key_version().startswith("1+model.")
        assert "model_dir" not in config.key_params() and "device" not in config.key_params()
        assert config.key_params()["steps"] == 50


# ---------------------------------------------------------------------------- scripts/gpu_smoke.py


class TestGpuSmokeScript:
    """The smoke script's ``--device cpu --tiny`` mode: every backend that can run here runs."""

    def test_tiny_cpu_run(self, tmp_path, monkeypatch):
        from scripts import gpu_smoke

        monkeypatch.delenv(_common.WEIGHTS_ROOT_ENV, raising=False)
        assert gpu_smoke.main(["--device", "cpu", "--tiny", "--out", str(tmp_path / "smoke"), "--skip-pipeline"]) == 0
        text = (tmp_path / "smoke" / "report.md").read_text()
        rows = {tuple(cell.strip() for cell in line.split("|")[1:3]): line for line in text.splitlines() if line.startswith("| ")}
        for stage, backend in (("segment", "grounded_sam2"), ("inpaint", "diffusion"), ("scale", "dinov2")):
            assert "| ok |" in rows[(stage, backend)], rows[(stage, backend)]
        for stage, backend in (("generate", "instantmesh"), ("generate", "hunyuan3d"), ("register", "foundationpose")):
            assert "| unavailable |" in rows[(stage, backend)]
        assert "git clone https://github.com/NVlabs/FoundationPose" in text

    @pytest.mark.slow
    @pytest.mark.timeout(900)  # ~70 CPU-s; minutes of wall on a loaded machine
    def test_tiny_whole_profile_on_generated_and_real_frames(self, tmp_path, monkeypatch):
        """The whole profile on 3 generated scenes and 3 real frames (the realdata folder, when
        present); one row per stage of the step table; everything under the one output folder."""
        import json

        from scenecomplete.pipeline.steps import stage_names
        from scripts import gpu_smoke

        monkeypatch.delenv(_common.WEIGHTS_ROOT_ENV, raising=False)
        out = tmp_path / "smoke"
        assert gpu_smoke.main(["--device", "cpu", "--tiny", "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert list(summary["stages"]) == list(stage_names())
        assert summary["generated"]["scenes"] == 3 and not summary["generated"]["failed"]
        if gpu_smoke.REALDATA.is_dir():
            assert summary["real"]["frames"] == 3
        text = (out / "report.md").read_text()
        assert "| segment | grounded_sam2 |" in text and "| inpaint | diffusion |" in text and "| scale | dinov2 |" in text
        assert all(str(path).startswith(str(out)) for path in summary["overrides"].values() if str(path).startswith("/"))
