"""The PartialDecomp baseline's voxel grid is capped: a ground-truth mask whose points reach
far into the background fails named, instead of sizing a grid by that distance."""

from __future__ import annotations

import numpy as np
import pytest

from scenecomplete.benchmark.baselines import MAX_SHELL_VOXELS, partial_decomp
from scenecomplete.errors import LimitExceeded
from scenecomplete.model import CameraIntrinsics, GroundTruth, GroundTruthObject, Pose, RGBDFrame, SceneSample


def sample_with_mask(far_depth_m: float | None) -> SceneSample:
    camera = CameraIntrinsics(fx=80.0, fy=80.0, cx=47.5, cy=35.5, width=96, height=72)
    depth = np.full((72, 96), 1.0, np.float32)
    depth[30:42, 40:56] = 0.8
    mask = np.zeros((72, 96), bool)
    mask[30:42, 40:56] = True
    if far_depth_m is not None:  # a few stray returns inside the mask, far behind the object
        for v, u in ((31, 41), (31, 54), (40, 41), (40, 54)):
            depth[v, u] = far_depth_m
    frame = RGBDFrame("s", np.zeros((72, 96, 3), np.uint8), depth, camera)
    gt = GroundTruthObject(
        object_id=1, instance_id=0, name="box", pose=Pose.identity(), mesh_source="", visible_mask=mask
    )
    return SceneSample(frame=frame, ground_truth=GroundTruth(objects=[gt]))


def test_an_ordinary_object_gets_its_shell():
    (mesh,) = partial_decomp(sample_with_mask(None)).meshes
    assert mesh.is_watertight


def test_a_mask_reaching_far_behind_fails_naming_the_object():
    with pytest.raises(LimitExceeded) as caught:
        partial_decomp(sample_with_mask(20.0))
    assert caught.value.source == "scene s, ground-truth object 0"
    assert "19.20 m" in caught.value.problem and f"{MAX_SHELL_VOXELS / 1e6:g} million voxels" in caught.value.problem
