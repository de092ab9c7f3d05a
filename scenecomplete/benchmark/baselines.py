"""Reference methods the pipeline is measured against (DESIGN.md, Evaluation).

* **PartialDecomp** — the paper's baseline: each object's raw partial point cloud. Volume
  metrics need a closed shape, so the points are voxelised (``PARTIAL_VOXEL`` = 5 mm, about the
  sensor's noise at these distances, dilated by one voxel so the shell has no holes) and closed
  by marching cubes: a shell as thick as the measurement is uncertain — generous for a surface.
* **PartialHull** — a stronger reading of the same baseline: the convex hull of each object's
  partial cloud. It fills the wedge between the visible faces without any knowledge the camera
  did not have (no table, no symmetry); reported so that no claim rests on a weak baseline.
* **HullExtrude** — the strong simple reference: each object's observed points plus their drop
  onto the table plane, convex hull. Uses ground-truth masks, so it is an upper reference for
  what the same idea would do with a perfect segmenter.
* **Oracle** — the ground-truth meshes: a sanity bound (MIoU 1, GC 0).

PartialDecomp and HullExtrude use ground-truth visible masks and the observed (noisy) depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from scenecomplete.datasets.meshes import object_mesh_in_camera
from scenecomplete.errors import LimitExceeded
from scenecomplete.geometry.plane import fit_plane_ransac, orient_plane, signed_distance
from scenecomplete.model import RGBDFrame, SceneSample
from scenecomplete.stages.shared import lift_mask

MIN_POINTS = 8
PARTIAL_VOXEL = 0.005
MAX_SHELL_VOXELS = 16_000_000
"""Most voxels of one PartialDecomp grid (a 0.8 m cube at 5 mm, about 10 bytes a voxel): a mask
whose points reach far into the background would otherwise size the grid by that distance."""


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """A method's output for one frame: camera-frame closed meshes and their visible masks.

    ``source_index[k]`` is the ground-truth object a baseline mesh was built from (None when
    the method found the object itself, as the pipeline does).
    """

    meshes: list[trimesh.Trimesh]
    masks: np.ndarray
    source_index: list[int | None]
    table_plane: np.ndarray | None


def estimate_table_plane(frame: RGBDFrame, object_masks: np.ndarray, seed: int = 0) -> np.ndarray | None:
    """The table plane from the pixels that are not on any object (RANSAC), normal towards the camera.

    Ground-truth formats (BOP, GraspNet-1B) do not record the table; its plane is what every
    pixel that is not an object says it is.
    """
    background = frame.valid_depth & ~np.any(object_masks, axis=0) if len(object_masks) else frame.valid_depth
    from scenecomplete.geometry.camera import backproject

    points = backproject(frame.depth, frame.intrinsics, background)
    if len(points) < 100:
        return None
    fit = fit_plane_ransac(points, np.random.default_rng(seed), threshold=0.006)
    return orient_plane(fit.plane)


def _hull(points: np.ndarray) -> trimesh.Trimesh | None:
    if len(points) < MIN_POINTS:
        return None
    try:
        hull = trimesh.convex.convex_hull(points)
    except Exception:  # qhull fails on degenerate (planar/collinear) sets
        jitter = np.random.default_rng(0).normal(scale=1e-4, size=points.shape)
        hull = trimesh.convex.convex_hull(points + jitter)
    return hull if hull.is_watertight and hull.volume > 0 else None


def _gt_masks(sample: SceneSample) -> np.ndarray:
    gt = sample.ground_truth
    masks = [] if gt is None else [o.visible_mask for o in gt.objects]
    if gt is None or any(mask is None for mask in masks):
        raise ValueError(f"{sample.frame.scene_id}: baselines need ground-truth visible masks")
    return np.stack([mask.astype(bool) for mask in masks if mask is not None])


def _voxel_shell(points: np.ndarray) -> trimesh.Trimesh | None:
    """Closed surface around the voxels the points occupy (one voxel of dilation)."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    if len(points) < MIN_POINTS:
        return None
    origin = points.min(axis=0) - 2 * PARTIAL_VOXEL
    index = np.floor((points - origin) / PARTIAL_VOXEL).astype(int)
    shape = index.max(axis=0) + 3
    if np.prod(shape.astype(np.float64)) > MAX_SHELL_VOXELS:
        span = points.max(axis=0) - points.min(axis=0)
        raise LimitExceeded(
            "PartialDecomp",
            f"an object's observed points span {span[0]:.2f} x {span[1]:.2f} x {span[2]:.2f} m, a voxel grid of "
            f"{'x'.join(map(str, shape))} at {PARTIAL_VOXEL * 1000:g} mm, over the limit of "
            f"{MAX_SHELL_VOXELS / 1e6:g} million voxels",
        )
    grid = np.zeros(shape, dtype=bool)
    grid[tuple(index.T)] = True
    grid = ndimage.binary_dilation(grid)
    vertices, faces, _, _ = marching_cubes(np.pad(grid, 1).astype(np.float32), level=0.5)
    mesh = trimesh.Trimesh((vertices - 1) * PARTIAL_VOXEL + origin, faces)
    mesh.fix_normals()
    return mesh if mesh.is_watertight else None


def _per_object(sample: SceneSample, close) -> Reconstruction:
    frame = sample.frame
    masks = _gt_masks(sample)
    meshes: list[trimesh.Trimesh] = []
    kept: list[np.ndarray] = []
    sources: list[int | None] = []
    for index, mask in enumerate(masks):
        try:
            closed = close(lift_mask(frame.depth, frame.intrinsics, mask))
        except LimitExceeded as error:
            raise LimitExceeded(f"scene {frame.scene_id}, ground-truth object {index}", error.problem) from error
        if closed is not None:
            meshes.append(closed)
            kept.append(mask)
            sources.append(index)
    return Reconstruction(meshes, _stack(kept, frame), sources, estimate_table_plane(frame, masks))


def partial_decomp(sample: SceneSample) -> Reconstruction:
    """Per object: its observed points (ground-truth mask) as a closed voxel shell."""
    return _per_object(sample, _voxel_shell)


def partial_hull(sample: SceneSample) -> Reconstruction:
    """Per object: the convex hull of its observed points (ground-truth mask)."""
    return _per_object(sample, _hull)


def hull_extrude(sample: SceneSample) -> Reconstruction:
    """Per object: convex hull of its observed points and their drop onto the table plane."""
    frame = sample.frame
    masks = _gt_masks(sample)
    plane = estimate_table_plane(frame, masks)
    meshes: list[trimesh.Trimesh] = []
    kept: list[np.ndarray] = []
    sources: list[int | None] = []
    for index, mask in enumerate(masks):
        points = lift_mask(frame.depth, frame.intrinsics, mask)
        if plane is not None and len(points):
            height = signed_distance(points, plane)
            points = np.concatenate([points, points - height[:, None] * plane[None, :3]])
        hull = _hull(points)
        if hull is not None:
            meshes.append(hull)
            kept.append(mask)
            sources.append(index)
    return Reconstruction(meshes, _stack(kept, frame), sources, plane)


def oracle(sample: SceneSample) -> Reconstruction:
    """The ground-truth meshes themselves."""
    masks = _gt_masks(sample)
    assert sample.ground_truth is not None  # _gt_masks raised otherwise
    meshes = [object_mesh_in_camera(o) for o in sample.ground_truth.objects]
    return Reconstruction(meshes, masks, list(range(len(meshes))), estimate_table_plane(sample.frame, masks))


def _stack(masks: list[np.ndarray], frame: RGBDFrame) -> np.ndarray:
    return np.stack(masks) if masks else np.zeros((0, *frame.shape), dtype=bool)


BASELINES = {"partial": partial_decomp, "partial_hull": partial_hull, "hull_extrude": hull_extrude, "oracle": oracle}
LABELS = {
    "partial": "PartialDecomp",
    "partial_hull": "PartialHull",
    "hull_extrude": "HullExtrude",
    "oracle": "Oracle",
    "pipeline": "SceneComplete",
}

VARIANTS = {
    "_seed0": "seed 0 only",
    "_best_of_k": "each object's best of K, picked with the ground truth",
    "_refined": "physically refined poses",
}
"""Method-name suffixes of the pipeline's comparison rows, with their report labels."""


def base_method(method: str) -> str:
    """The method a comparison row belongs to (``pipeline_seed0`` -> ``pipeline``)."""
    for suffix in VARIANTS:
        if method.endswith(suffix):
            return method[: -len(suffix)]
    return method
