"""The flows check their pipeline once, as they resolve it, before the first scene."""

from __future__ import annotations

import pytest

from flows.params import PipelineChoice, resolve_config
from scenecomplete.pipeline.doctor import PreflightFailed


def test_a_flow_without_the_profiles_weights_fails_before_any_scene_with_the_list(tmp_path, monkeypatch):
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(tmp_path / "no-weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "no-hf-cache"))
    monkeypatch.setenv("SCENECOMPLETE_VLM_BASE_URL", "http://vlm.invalid/v1")
    with pytest.raises(PreflightFailed) as failed:
        resolve_config(PipelineChoice(profile="foundation"))
    text = "\n".join(failed.value.problems)
    assert "segment.grounded_sam2: Grounding DINO (grounding_dino_dir)" in text
    assert "scale.dinov2: DINOv2 (dinov2_dir)" in text
    assert "enumerate.vlm: VLM server: http://vlm.invalid/v1/models is unreachable" in text
    # The device is the workers' business: no CUDA here is not a reason to refuse the flow.
    assert "no CUDA device is visible" not in text


def test_the_classical_default_passes():
    assert resolve_config(None).profile == "classical"
