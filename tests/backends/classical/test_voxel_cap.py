"""The classical generator's voxel cap: a grid larger than generate.max_voxels is refused,
named, before any of it is allocated; the cap never changes a result or a key."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.backends.classical.generate import ClassicalGenerateConfig
from scenecomplete.errors import LimitExceeded
from tests.backends.classical.tabletop_scenes import render
from tests.backends.classical.test_generate import EYE_45, TARGET, request_for
from tests.backends.classical.test_shapes import BOX


@pytest.fixture(scope="module")
def box_request():
    return request_for(render([BOX], np.random.default_rng(5), eye=EYE_45, target=TARGET))


def test_a_grid_over_the_cap_names_the_object_and_the_setting(box_request):
    with pytest.raises(LimitExceeded) as caught:
        ClassicalGenerateConfig(max_voxels=1000).build().observe(box_request)
    message = str(caught.value)
    assert f"object {box_request.object_index}" in caught.value.source
    assert "generate.max_voxels" in message and "million voxels" in message


def test_an_ordinary_object_is_far_below_the_default_cap(box_request):
    config = ClassicalGenerateConfig()
    grid = config.build().observe(box_request).grid
    assert np.prod(grid.shape) * 20 < config.max_voxels


def test_the_cap_is_in_no_artifact_key():
    assert ClassicalGenerateConfig(max_voxels=10_000).key_params() == ClassicalGenerateConfig().key_params()
    assert "max_voxels" not in ClassicalGenerateConfig().key_params()
