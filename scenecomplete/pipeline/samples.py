"""A scene's samples: the complete scenes selection drew, and how uncertain each object is.

Written by the export beside the top-1 files when selection drew more than one scene
(``select.samples`` > 1, ``scenecomplete run --samples N``), under the commit's version folder:

```
v/<version>/samples.json                 per sample: weight, score, and each object's hypothesis
v/<version>/samples/<k>/scene.glb        sample k, every object placed (k = 0 is the top-1 scene)
v/<version>/uncertainty/obj_NNN.npz      the object's occupancy-probability grid
v/<version>/uncertainty.png              the input beside the top-1 scene coloured by uncertainty
```

**Uncertainty of an object**: the disagreement of its hypotheses, ``sum_h w_h (1 - IoU(h, top-1))``
with ``w_h`` the posterior weights (0: every hypothesis is the top-1's shape; 1: none overlaps
it). **Occupancy-probability grid**: ``p(x) = sum_h w_h [x inside hypothesis h]`` on a regular
camera-frame grid over the hypotheses' joint bounds; the ``.npz`` holds ``probability``
(``(nx, ny, nz)`` float16), ``origin`` (``(3,)``, the centre of cell ``(0, 0, 0)``, metres),
``voxel`` (edge, metres) and ``frame`` ("camera"), so cell ``(i, j, k)`` is at
``origin + voxel * (i, j, k)``. NumPy reads it with ``np.load``; any zip tool opens it.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from scenecomplete.geometry.render import MeshRaycaster
from scenecomplete.pipeline.results import RegisterResult, SelectResult
from scenecomplete.storage import ArtifactStore

GRID_CELLS = 40
"""Cells of the uncertainty grid along the longest side of an object's hypotheses' bounds."""


@dataclass(frozen=True)
class ObjectUncertainty:
    """One object's uncertainty: the number and its occupancy-probability grid (module docstring)."""

    object_index: int
    value: float
    probability: np.ndarray
    origin: np.ndarray
    voxel: float

    def npz_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            probability=self.probability.astype(np.float16),
            origin=self.origin,
            voxel=np.float64(self.voxel),
            frame=np.array("camera"),
        )
        return buffer.getvalue()


def hypothesis_weights(selection: SelectResult, index: int, seeds: Sequence[int]) -> np.ndarray:
    """``(K,)`` posterior weights of an object's hypotheses (uniform where none were recorded)."""
    weights = np.array([selection.terms.get(f"{index}/{seed}", {}).get("weight", np.nan) for seed in seeds])
    if not np.all(np.isfinite(weights)) or weights.sum() <= 0:
        return np.full(len(seeds), 1.0 / len(seeds))
    return weights / weights.sum()


def object_uncertainty(index: int, placed: Sequence, weights: np.ndarray, cells: int = GRID_CELLS) -> ObjectUncertainty:
    """The uncertainty of an object from its placed hypotheses (camera frame), top-1 first."""
    low = np.min([mesh.bounds[0] for mesh in placed], axis=0)
    high = np.max([mesh.bounds[1] for mesh in placed], axis=0)
    voxel = float(np.max(high - low)) / cells
    counts = np.maximum(1, np.ceil((high - low) / voxel).astype(int))
    origin = low + 0.5 * voxel
    axes = [origin[d] + voxel * np.arange(counts[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.stack([MeshRaycaster(mesh).occupancy(grid) for mesh in placed])
    probability = (weights[:, None] * inside).sum(axis=0).reshape(tuple(counts))
    top = inside[0]
    union = (inside | top[None]).sum(axis=1)
    iou = np.where(union > 0, (inside & top[None]).sum(axis=1) / np.maximum(union, 1), 1.0)
    value = float(np.sum(weights * (1.0 - iou)))
    return ObjectUncertainty(index, value, probability.astype(np.float32), origin, voxel)


def samples_document(scene_id: str, selection: SelectResult, prompts: dict[int, str], glb_keys: Sequence[str],
                     uncertainties: Sequence[ObjectUncertainty], grid_keys: dict[int, str]) -> dict:
    """``samples.json``: every drawn scene with its weight and each object's hypothesis."""
    return {
        "scene_id": scene_id,
        "frame": "camera (OpenCV: x right, y down, z forward), metres",
        "note": "sample 0 is the top-1 scene; weights are normalised over the samples; seed names the hypothesis",
        "samples": [
            {
                "index": k,
                "weight": sample.weight,
                "score": sample.score,
                "scene_glb": glb_keys[k],
                "objects": [{"index": i, "prompt": prompts.get(i, ""), "seed": seed} for i, seed in sorted(sample.choice.items())],
            }
            for k, sample in enumerate(selection.samples)
        ],
        "uncertainty": [
            {"index": u.object_index, "value": u.value, "grid": grid_keys[u.object_index], "voxel": u.voxel}
            for u in uncertainties
        ],
    }


def write_samples(
    store: ArtifactStore,
    key: Callable[[str], str],
    scene_id: str,
    selection: SelectResult,
    registered: dict[tuple[int, int], RegisterResult],
    prompts: dict[int, str],
    scene_glb: Callable[[list], bytes],
) -> tuple[dict, list[ObjectUncertainty]]:
    """Write the samples' files (module docstring); returns their manifest roles and the uncertainties."""
    meshes: dict[tuple[int, int], object] = {}

    def placed(index: int, seed: int):
        if (index, seed) not in meshes:
            mesh = store.get_mesh(registered[(index, seed)].mesh)
            meshes[(index, seed)] = (mesh, registered[(index, seed)].pose.as_matrix())
        return meshes[(index, seed)]

    files = {}
    glb_keys = []
    for k, sample in enumerate(selection.samples):
        objects = [(i, prompts.get(i, ""), *placed(i, seed)) for i, seed in sorted(sample.choice.items())]
        glb_keys.append(key(f"samples/{k}/scene.glb"))
        files[f"sample/{k}/scene_glb"] = store.put_bytes(glb_keys[-1], scene_glb(objects), "model/gltf-binary")
    uncertainties, grid_keys = [], {}
    for index, order in sorted(selection.ranking.items()):
        seeds = list(order)
        in_camera = []
        for seed in seeds:
            mesh, pose = placed(index, seed)
            copy = mesh.copy()
            copy.apply_transform(pose)
            in_camera.append(copy)
        uncertainty = object_uncertainty(index, in_camera, hypothesis_weights(selection, index, seeds))
        uncertainties.append(uncertainty)
        grid_keys[index] = key(f"uncertainty/obj_{index:03d}.npz")
        files[f"uncertainty/{index}"] = store.put_bytes(grid_keys[index], uncertainty.npz_bytes(), "application/x-npz")
    document = samples_document(scene_id, selection, prompts, glb_keys, uncertainties, grid_keys)
    files["samples"] = store.put_json(key("samples.json"), document)
    return files, uncertainties


def uncertainty_colours(values: Sequence[float]) -> np.ndarray:
    """``(N, 3)`` uint8: blue (0, certain) through yellow to red (0.5 and above, uncertain)."""
    t = np.clip(np.asarray(values, dtype=np.float64) / 0.5, 0.0, 1.0)[:, None]
    blue, yellow, red = np.array([40, 90, 220.0]), np.array([240, 220, 40.0]), np.array([220, 30, 30.0])
    low = blue + (yellow - blue) * np.clip(2 * t, 0, 1)
    return np.where(t < 0.5, low, yellow + (red - yellow) * np.clip(2 * t - 1, 0, 1)).astype(np.uint8)
