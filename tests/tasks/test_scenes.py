"""The scene tasks read frames under the pipeline's ingest.limits, so an override set for a
dataset flow takes effect there as it does on the command line."""

from __future__ import annotations

import pytest

from scenecomplete.datasets.limits import FrameLimits
from scenecomplete.errors import InputError
from scenecomplete.pipeline.config import IngestConfig
from scenecomplete.storage import ArtifactStore
from tasks.scenes import ingest_task
from tests.support.hostile import build_case


def test_the_ingest_task_applies_the_limits_and_their_override(tmp_path):
    folder = build_case(tmp_path, "depth_in_metres")
    store = ArtifactStore(str(tmp_path / "store"))
    with pytest.raises(InputError, match="depth is not in millimetres"):
        ingest_task.fn(str(folder), None, "depth_in_metres", store, IngestConfig())
    accepted = IngestConfig(filter_depth=False, limits=FrameLimits(accept_depth_units=True))
    frame_ref = ingest_task.fn(str(folder), None, "depth_in_metres", store, accepted)
    assert frame_ref.scene_id == "depth_in_metres"
