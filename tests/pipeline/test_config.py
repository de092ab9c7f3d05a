"""Profiles, YAML files and overrides build the pipeline configuration; mistakes are clear errors."""

from __future__ import annotations

import pytest

from scenecomplete.errors import ConfigError
from scenecomplete.pipeline.config import PROFILES, PipelineConfig, load_pipeline_config
from scenecomplete.stages import STAGES, backend_names


def test_classical_profile_is_complete_and_round_trips():
    config = load_pipeline_config("classical", seeds=3)
    assert config.profile == "classical" and config.seeds == 3
    assert all(config.stage(stage).name == "classical" for stage in STAGES)
    assert PipelineConfig.model_validate_json(config.model_dump_json()) == config


def test_every_profile_names_registered_backends():
    names = backend_names()
    for profile, stages in PROFILES.items():
        for stage, spec in stages.items():
            name = spec if isinstance(spec, str) else spec["backend"]
            assert name in names[stage], f"profile {profile}: {stage} backend {name} is not registered"


def test_overrides_and_yaml(tmp_path):
    config_file = tmp_path / "pipeline.yaml"
    config_file.write_text("seeds: 2\ngenerate:\n  free_margin: 0.01\n")
    config = load_pipeline_config(config_file=config_file, overrides={"select.backend": "classical"})
    assert config.seeds == 2
    assert config.stage("generate").free_margin == 0.01
    assert config.profile == "classical"  # same backends, other parameters


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"profile": "nope"}, "unknown profile"),
        ({"overrides": {"generate.backend": "nope"}}, "unknown generate backend 'nope'"),
        ({"overrides": {"generate.no_such_field": 1}}, "no_such_field"),
        ({"overrides": {"generate": 1}}, "<stage>.<field>"),
    ],
)
def test_mistakes_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        load_pipeline_config(**kwargs)


def test_yaml_with_unknown_key(tmp_path):
    config_file = tmp_path / "bad.yaml"
    config_file.write_text("genrate: classical\n")
    with pytest.raises(ConfigError, match="unknown key 'genrate'"):
        load_pipeline_config(config_file=config_file)


def test_ingest_section_from_yaml_and_overrides(tmp_path):
    default = load_pipeline_config()
    assert default.ingest.filter_depth  # real-sensor depth is filtered unless asked otherwise
    config_file = tmp_path / "pipeline.yaml"
    config_file.write_text("ingest:\n  depth_filter:\n    noise_k: 4.0\n")
    config = load_pipeline_config(config_file=config_file, overrides={"ingest.depth_filter.flying_radius_px": 1})
    assert config.ingest.depth_filter.noise_k == 4.0 and config.ingest.depth_filter.flying_radius_px == 1
    assert config.profile == "classical"
    assert not load_pipeline_config(overrides={"ingest.filter_depth": False}).ingest.filter_depth
    assert PipelineConfig.model_validate_json(config.model_dump_json()) == config


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"ingest.depth_filter.no_such_field": 1}, "ingest.depth_filter.no_such_field"),
        ({"ingest.depth_filter.noise_k": -1}, "ingest.depth_filter.noise_k"),
        ({"ingest.filter": True}, "ingest.filter"),
    ],
)
def test_ingest_mistakes_name_the_setting(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_pipeline_config(overrides=overrides)
