"""Cache keys of stored results stay what they were: the digests below were computed by the code
that wrote results already in users' stores, so a change to how a step's identity is derived
(its inputs, its seed, its parameters) that alters any of them orphans every stored result."""

from __future__ import annotations

from typing import ClassVar

import pytest

from scenecomplete.model import ArtifactRef, CameraIntrinsics, FrameRef, ObjectMask, ObjectPrompt, Pose, Provenance
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.results import (
    EnumerateResult,
    GenerateResult,
    InpaintResult,
    RegisterResult,
    ScaleResult,
    SegmentResult,
)
from scenecomplete.stages.registry import BackendConfig


def _config(stage_name: str) -> BackendConfig:
    class Pinned(BackendConfig):
        stage: ClassVar[str] = stage_name
        name: ClassVar[str] = "pinned"
        version: ClassVar[str] = "7"
        threshold: float = 0.25

    return Pinned()


def _ref(label: str) -> ArtifactRef:
    return ArtifactRef(key=f"inputs/{label}", sha256=(label * 64)[:64], media_type="application/octet-stream", size=1)


CAMERA = CameraIntrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
FILTER = Provenance(stage="ingest", backend="depth_filter", version="1", params={"noise_k": 3.0}, inputs=("c" * 64,))
RAW = FrameRef(scene_id="s", rgb=_ref("a"), depth=_ref("b"), intrinsics=CAMERA)
FILTERED = FrameRef(scene_id="s", rgb=_ref("a"), depth=_ref("d"), intrinsics=CAMERA, raw_depth=_ref("c"), ingest=FILTER)

ENUMERATED = EnumerateResult(digest="e" * 64, prompts=(ObjectPrompt(text="red box"),))
SEGMENTED = SegmentResult(
    digest="f" * 64,
    masks=(ObjectMask(object_index=0, prompt=ObjectPrompt(text="red box"), mask=_ref("m"), score=0.9, bbox=(0, 0, 2, 2), area=4),),
    table_plane=(0.0, 0.0, -1.0, 1.0),
)
INPAINTED = InpaintResult(digest="1" * 64, object_index=0, seed=2, amodal_mask=_ref("m"), amodal_rgb=_ref("r"), crop=(0, 0, 2, 2))
GENERATED = GenerateResult(
    digest="2" * 64, object_index=0, seed=2, mesh=_ref("g"), view_pose=Pose.identity(), view_intrinsics=CAMERA, metric=True
)
SCALED = ScaleResult(digest="3" * 64, object_index=0, seed=2, scale=1.5)
REGISTERED = [
    RegisterResult(
        digest=digit * 64, object_index=index, seed=seed, mesh=_ref("h"), pose=Pose.identity(), fitness=1.0, rmse=0.0, watertight=True
    )
    for digit, index, seed in (("5", 1, 0), ("4", 0, 1))
]

CALLS = {
    "enumerate": (RAW,),
    "segment": (RAW, ENUMERATED),
    "inpaint": (RAW, SEGMENTED, 0, 2),
    "generate": (RAW, SEGMENTED, INPAINTED),
    "scale": (RAW, SEGMENTED, INPAINTED, GENERATED),
    "register": (RAW, SEGMENTED, INPAINTED, GENERATED, SCALED),
    "select": (RAW, SEGMENTED, REGISTERED),
}

PINNED = {
    "enumerate": "8d6655b178a5236e61b437f81144cbd4",
    "segment": "c0aacfc43758b87ada55a82063dd28c0",
    "inpaint": "68e96a33c270829ab37ce1c4a0098de2",
    "generate": "e23e630772ebbdcaba8feb4457f60c23",
    "scale": "e8d1da9a8c3af704f85604cb80172b6e",
    "register": "20c29599c32e13f5fb8e0c979c61f273",
    "select": "c35a591b142bb17e981265ca5868e2f5",
}
PINNED_FILTERED = {
    "enumerate": "7ef6970bb89b727b439427aa7debb23f",
    "segment": "b845726df1697284763206fd3484a223",
    "inpaint": "876733d16a24c806f89f30bbeeb747df",
    "select": "f50ae58167e3dc867c4911f84efe5641",
}


@pytest.mark.parametrize("stage", list(CALLS))
def test_step_digests_are_those_stored_results_carry(stage):
    assert steps.step_digest(_config(stage), *CALLS[stage]) == PINNED[stage]


@pytest.mark.parametrize("stage", ["enumerate", "segment", "inpaint", "select"])
def test_step_digests_of_a_filtered_frame_are_those_stored_results_carry(stage):
    args = (FILTERED, *CALLS[stage][1:])
    assert steps.step_digest(_config(stage), *args) == PINNED_FILTERED[stage]
