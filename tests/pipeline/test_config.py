"""Profiles, YAML files and overrides build the pipeline configuration; mistakes are clear errors."""

from __future__ import annotations

import pytest

from scenecomplete.errors import ConfigError
from scenecomplete.pipeline.config import PROFILES, PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.steps import stage_names
from scenecomplete.stages import backend_names


def test_classical_profile_is_complete_and_round_trips():
    config = load_pipeline_config("classical", seeds=3)
    assert config.profile == "classical" and config.seeds == 3
    # Every stage's classical backend, and the simulator export (CPU, no weights either).
    assert {stage: config.stage(stage).name for stage in stage_names()} == {
        **{stage: "classical" for stage in stage_names() if stage != "simulate"},
        "simulate": "mujoco",
    }
    assert PipelineConfig.model_validate_json(config.model_dump_json()) == config


def test_every_profile_names_registered_backends():
    names = backend_names()
    for profile, tree in PROFILES.items():
        for stage in stage_names():
            name = tree[stage]["backend"]
            assert name in names.get(stage, []), f"profile {profile}: {stage} backend {name} is not registered"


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
        ({"overrides": {"generate": 1}}, "generate.<field>"),
        ({"overrides": {"generate.free_margin": -1.0}}, "generate.free_margin: Input should be"),
        ({"overrides": {"genrate.backend": "classical"}}, "unknown key 'genrate'; did you mean 'generate'"),
        ({"overrides": {"seeds": 0}}, "seeds: Input should be greater than or equal to 1"),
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


def test_an_override_at_any_depth_names_an_unknown_key_and_the_valid_ones():
    with pytest.raises(ConfigError) as raised:
        load_pipeline_config(overrides={"segment.analysis.colr_merge": 12})
    message = str(raised.value)
    assert "\n" not in message
    assert "unknown key 'colr_merge' under segment.analysis; did you mean 'colour_merge'?" in message
    assert "colour_merge, " in message and "plane_threshold" in message  # the valid keys at that level


def test_the_tabletop_analysis_is_one_section_read_by_enumerate_and_segment():
    default = load_pipeline_config()
    for dotted in ("analysis.colour_merge", "segment.analysis.colour_merge", "enumerate.analysis.colour_merge"):
        config = load_pipeline_config(overrides={dotted: 12})
        assert config.stage("enumerate").analysis.colour_merge == 12.0, dotted
        assert config.stage("segment").analysis.colour_merge == 12.0, dotted
        assert config.profile == "classical"
        # Both stages' cache keys follow the one section; the stages downstream follow segment's.
        for stage in ("enumerate", "segment"):
            assert config.stage(stage).key_params() != default.stage(stage).key_params()
        assert [stage for stage, c in config.stages.items() if "analysis" in c.shared] == ["enumerate", "segment"]


def test_the_shared_analysis_keeps_the_keys_each_stage_had_alone():
    from scenecomplete.backends.classical.enumerate import ClassicalEnumerateConfig
    from scenecomplete.backends.classical.segment import ClassicalSegmentConfig

    config = load_pipeline_config()
    assert config.stage("enumerate").key_params() == ClassicalEnumerateConfig().key_params()
    assert config.stage("segment").key_params() == ClassicalSegmentConfig().key_params()


def test_the_shared_analysis_in_yaml_then_overrides(tmp_path):
    config_file = tmp_path / "pipeline.yaml"
    config_file.write_text("segment:\n  analysis:\n    colour_merge: 12\n    seed: 3\n")
    config = load_pipeline_config(config_file=config_file, overrides={"analysis.colour_merge": 9})
    assert [config.stage(s).analysis.colour_merge for s in ("enumerate", "segment")] == [9.0, 9.0]
    assert [config.stage(s).analysis.seed for s in ("enumerate", "segment")] == [3, 3]
    assert PipelineConfig.model_validate_json(config.model_dump_json()) == config


def test_one_document_cannot_set_the_shared_analysis_to_two_values(tmp_path):
    config_file = tmp_path / "split.yaml"
    config_file.write_text("enumerate:\n  analysis: {colour_merge: 10}\nsegment:\n  analysis: {colour_merge: 12}\n")
    with pytest.raises(ConfigError, match="set analysis.colour_merge once"):
        load_pipeline_config(config_file=config_file)


def test_a_pipeline_config_built_by_hand_cannot_split_the_analysis():
    from scenecomplete.backends.classical.segment import ClassicalSegmentConfig

    stages = dict(load_pipeline_config().stages)
    stages["segment"] = ClassicalSegmentConfig(analysis={"colour_merge": 12.0})
    with pytest.raises(ValueError, match="one section shared by both stages"):
        PipelineConfig(stages=stages)


def test_a_shared_section_no_backend_reads_is_an_error():
    overrides = {"enumerate.backend": "vlm", "segment.backend": "grounded_sam2", "analysis.colour_merge": 12}
    with pytest.raises(ConfigError, match="unknown key 'analysis'"):
        load_pipeline_config(overrides=overrides)
    with pytest.raises(ConfigError, match="'analysis' is set, but no backend of this pipeline reads it"):
        load_pipeline_config(overrides={"analysis.colour_merge": 12, "enumerate.backend": "vlm", "segment.backend": "grounded_sam2"})


def test_another_backend_starts_from_its_own_defaults():
    config = load_pipeline_config(overrides={"segment.duplicate_iou": 0.4, "segment.backend": "grounded_sam2"})
    assert config.stage("segment").name == "grounded_sam2" and config.profile == "custom"
    assert config.stage("segment").duplicate_iou == type(config.stage("segment"))().duplicate_iou != 0.4
