"""The classical enumerator: one colour-and-shape prompt per object on the table."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.enumerate import ClassicalEnumerateConfig, ClassicalEnumerator
from scenecomplete.backends.classical.tabletop import TabletopParams
from scenecomplete.model import ObjectPrompt
from scenecomplete.stages.contracts import Enumerator
from tests.backends.classical.tabletop_scenes import cluttered_scene, empty_table_scene


@pytest.fixture(scope="module")
def scene():
    return cluttered_scene(np.random.default_rng(0))


def test_config_builds_an_enumerator():
    config = ClassicalEnumerateConfig()
    assert (config.stage, config.name) == ("enumerate", "classical")
    assert config.version
    enumerator = config.build()
    assert isinstance(enumerator, ClassicalEnumerator)
    assert isinstance(enumerator, Enumerator)
    assert config.describe()["backend"] == "classical"
    for name, field in ClassicalEnumerateConfig.model_fields.items():
        assert field.description, name
    for name, field in TabletopParams.model_fields.items():
        assert field.description, name


def test_config_overrides_a_field_and_keys_differ():
    default = ClassicalEnumerateConfig()
    tuned = ClassicalEnumerateConfig(analysis={"colour_merge": 12.0})
    assert tuned.analysis.colour_merge == 12.0
    assert tuned.key_params() != default.key_params()
    with pytest.raises(ValueError):
        ClassicalEnumerateConfig(analysis={"no_such_field": 1})


def test_one_prompt_per_object_named_by_colour(scene):
    prompts = ClassicalEnumerateConfig().build().enumerate(scene.frame)
    assert len(prompts) == 4
    assert all(isinstance(p, ObjectPrompt) and 0.0 <= p.score <= 1.0 for p in prompts)
    texts = sorted(p.text for p in prompts)
    assert texts == ["blue cylinder", "green round object", "red box", "yellow box"]
    scores = [p.score for p in prompts]
    assert scores == sorted(scores, reverse=True)


def test_empty_table_gives_no_prompts():
    frame = empty_table_scene(np.random.default_rng(0)).frame
    assert ClassicalEnumerateConfig().build().enumerate(frame) == []
