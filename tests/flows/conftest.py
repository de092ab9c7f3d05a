"""One real Prefect API server for every flow test of the session."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.pipeline.simple_backends import box_frame
from tests.support.s3server import (
    reset_s3fs_listings,
    s3_bucket,
    s3_private_server,
    s3_server,
)

__all__ = ["s3_bucket", "s3_private_server", "s3_server"]


# A task refused a slot of a tag's concurrency limit asks again after the limit's average slot
# occupancy, capped by this (30 s by default); test tasks hold slots for tens of milliseconds.
os.environ.setdefault("PREFECT_SERVER_TASKS_TAG_CONCURRENCY_SLOT_WAIT_SECONDS", "0.2")


@pytest.fixture(scope="session", autouse=True)
def prefect_server():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


def write_upstream_scene(root: Path, frame) -> Path:
    """Write a frame in the upstream SceneComplete layout (rgb.png, depth.png in mm, cam_K.txt)."""
    folder = root / frame.scene_id
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "rgb.png"), np.ascontiguousarray(frame.rgb[:, :, ::-1]))
    cv2.imwrite(str(folder / "depth.png"), np.round(frame.depth * 1000).astype(np.uint16))
    np.savetxt(folder / "cam_K.txt", frame.intrinsics.matrix)
    return folder


@pytest.fixture
def box_dataset(tmp_path) -> Path:
    """Three tiny scenes of boxes in front of a table, in the upstream layout."""
    root = tmp_path / "dataset"
    for index, boxes in enumerate([((-0.1, 0.0), (0.1, 0.02)), ((0.0, 0.0),), ((-0.12, 0.03), (0.0, -0.02), (0.12, 0.0))]):
        write_upstream_scene(root, box_frame(f"scene{index}", boxes=boxes))
    return root


@pytest.fixture
def s3_env(monkeypatch):
    """Point ``s3_options_from_env`` at a test server, with botocore's own retries off (so the
    flow's retries are what covers an outage) and rclone's checksum quirk allowed (see s3server)."""

    def apply(server) -> None:
        for name, value in server.env().items():
            monkeypatch.setenv(name, value)
        monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
        monkeypatch.setenv("AWS_RETRY_MODE", "standard")
        monkeypatch.setenv("AWS_RESPONSE_CHECKSUM_VALIDATION", "when_required")
        reset_s3fs_listings()

    return apply
