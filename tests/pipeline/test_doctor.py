"""The doctor and the preflight: every stage of a profile checked, everything missing listed at once."""

from __future__ import annotations

import time

import pytest

from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.doctor import PreflightFailed, diagnose, preflight, problems
from scenecomplete.pipeline.steps import stage_names
from scenecomplete.stages.checks import ASPECTS


@pytest.fixture(autouse=True)
def _nothing_installed_here(tmp_path, monkeypatch):
    """No weights anywhere and a VLM host that does not exist, whatever this machine holds."""
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(tmp_path / "no-weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "no-hf-cache"))
    monkeypatch.setenv("SCENECOMPLETE_VLM_BASE_URL", "http://vlm.invalid/v1")


@pytest.mark.parametrize("profile", ["classical", "foundation", "foundation-offline"])
def test_the_doctor_has_one_row_per_stage_of_the_step_table(profile):
    diagnoses = diagnose(load_pipeline_config(profile))
    assert [d.stage for d in diagnoses] == list(stage_names())
    config = load_pipeline_config(profile)
    assert [d.backend for d in diagnoses] == [config.stage(s).name for s in stage_names()]
    for d in diagnoses:
        assert all(check.aspect in ASPECTS for check in d.checks)


def test_the_classical_profile_needs_no_weights_device_or_endpoint_and_passes_its_preflight():
    diagnoses = preflight(load_pipeline_config("classical"))
    assert all(d.ok for d in diagnoses)
    assert not [c for d in diagnoses for c in d.checks if c.aspect != "package"]


def test_the_foundation_preflight_fails_fast_naming_every_missing_weight_and_the_vlm():
    started = time.perf_counter()
    with pytest.raises(PreflightFailed) as failed:
        preflight(load_pipeline_config("foundation"))
    assert time.perf_counter() - started < 30
    text = "\n".join(failed.value.problems)
    for expected in ("enumerate.vlm: VLM server: http://vlm.invalid/v1/models is unreachable",
                     "segment.grounded_sam2: Grounding DINO (grounding_dino_dir)", "segment.grounded_sam2: SAM 2 (sam2_dir)",
                     "inpaint.diffusion: diffusion inpainting pipeline", "scale.dinov2: DINOv2 (dinov2_dir)",
                     "generate.instantmesh: InstantMesh code (clone)", "register.foundationpose: FoundationPose clone"):
        assert expected in text
    assert "scenecomplete doctor --profile foundation" in str(failed.value)
    # A fix is given once per backend: the clone's weights are missing for the clone's reason.
    assert len(set(failed.value.problems)) == len(failed.value.problems)
    assert text.count("git clone https://github.com/NVlabs/FoundationPose") == 1


def test_the_offline_profile_asks_no_vlm():
    diagnoses = diagnose(load_pipeline_config("foundation-offline"))
    assert not [c for d in diagnoses for c in d.checks if c.aspect == "endpoint"]
    assert "vlm" not in {d.backend for d in diagnoses}


def test_a_backends_missing_packages_share_one_line():
    diagnoses = diagnose(load_pipeline_config("foundation"), ["package"])
    lines = [line for line in problems(diagnoses) if line.startswith("generate.instantmesh") and "not importable" in line]
    assert len(lines) <= 1


def test_the_flows_preflight_can_leave_the_device_to_the_workers():
    diagnoses = diagnose(load_pipeline_config("foundation"), ["package", "weights", "endpoint"])
    assert not [c for d in diagnoses for c in d.checks if c.aspect == "device"]
