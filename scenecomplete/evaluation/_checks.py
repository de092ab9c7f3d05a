"""Boundary checks of the evaluation package: one place, precise messages.

Every public metric function passes its inputs through these helpers first. Each raises
:class:`~scenecomplete.errors.InputError` whose ``source`` is the argument's name (with an index
where it is one of a list, e.g. ``recon_meshes[2]``) and whose problem says what is wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

from scenecomplete.errors import InputError

RngLike = int | np.random.Generator | np.random.SeedSequence | None
"""What every sampling function accepts as its source of randomness: a seed or a generator."""


def as_rng(rng: RngLike, name: str = "rng") -> np.random.Generator:
    """A ``numpy.random.Generator`` from a seed, a ``SeedSequence`` or a generator (never global)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer, np.random.SeedSequence)):
        if isinstance(rng, (int, np.integer)) and rng < 0:
            raise InputError(name, f"seed must be non-negative, got {rng}")
        return np.random.default_rng(rng)
    raise InputError(name, f"expected an int seed or numpy.random.Generator, got {type(rng).__name__}")


def spawn(rng: RngLike, n: int, name: str = "rng") -> list[np.random.Generator]:
    """``n`` independent child generators of ``rng`` (so each metric has its own stream)."""
    return list(as_rng(rng, name).spawn(n))


def positive(value: Any, name: str, *, allow_zero: bool = False) -> float:
    """A finite float ``> 0`` (or ``>= 0`` with ``allow_zero``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(name, f"expected a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise InputError(name, f"must be finite and {bound}, got {value!r}")
    return v


def count(value: Any, name: str, *, minimum: int = 1) -> int:
    """An integer ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(name, f"expected an integer, got {value!r}")
    if value < minimum:
        raise InputError(name, f"must be >= {minimum}, got {value}")
    return int(value)


def as_points(points: Any, name: str, *, min_count: int = 1) -> np.ndarray:
    """``(N, 3)`` finite float64 points, ``N >= min_count``."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(name, f"points must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] < min_count:
        raise InputError(name, f"needs at least {min_count} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, f"{int((~np.isfinite(arr)).any(axis=1).sum())} points are NaN or infinite")
    return arr


def boundary_edge_count(mesh: trimesh.Trimesh) -> int:
    """Number of edges used by exactly one face (0 for a closed surface)."""
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    keys = np.sort(edges[:, 0] * (int(edges.max()) + 1) + edges[:, 1])
    # run lengths of equal keys
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    counts = np.diff(np.r_[starts, len(keys)])
    return int((counts == 1).sum())


def as_mesh(mesh: Any, name: str, *, require_closed: bool = False) -> trimesh.Trimesh:
    """A ``trimesh.Trimesh`` with faces and finite vertices (metres); closed and outward if asked."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(name, f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise InputError(name, "mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(name, "mesh has NaN or infinite vertices")
    if require_closed:
        open_edges = boundary_edge_count(mesh)
        if open_edges:
            raise InputError(
                name,
                f"mesh is not closed ({open_edges} boundary edges): inside tests and volumes need a "
                "watertight surface",
            )
        if mesh.volume < 0:
            raise InputError(
                name, "mesh faces are wound inward (negative volume): normals must point outward"
            )
    return mesh


def as_meshes(
    meshes: Any, name: str, *, allow_empty: bool = False, require_closed: bool = False
) -> list[trimesh.Trimesh]:
    """A list of checked meshes; a single ``Trimesh`` is not accepted in place of a list."""
    if isinstance(meshes, trimesh.Trimesh) or not isinstance(meshes, Sequence):
        raise InputError(name, f"expected a sequence of trimesh.Trimesh, got {type(meshes).__name__}")
    if not meshes and not allow_empty:
        raise InputError(name, "needs at least one mesh, got none")
    return [as_mesh(m, f"{name}[{i}]", require_closed=require_closed) for i, m in enumerate(meshes)]


def as_plane(plane: Any, name: str) -> np.ndarray:
    """A ``(4,)`` plane ``n . x + d = 0`` rescaled so that ``|n| = 1`` (normal kept, pointing up)."""
    arr = np.asarray(plane, dtype=np.float64).reshape(-1)
    if arr.shape != (4,):
        raise InputError(name, f"plane must be 4 numbers (nx, ny, nz, d), got shape {np.shape(plane)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "plane has NaN or infinite coefficients")
    norm = np.linalg.norm(arr[:3])
    if norm < 1e-12:
        raise InputError(name, "plane normal is zero")
    return arr / norm


def as_masks(masks: Any, name: str, *, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``(K, H, W)`` bool from a sequence of ``(H, W)`` masks (or a stacked array); ``K`` may be 0."""
    if isinstance(masks, np.ndarray) and masks.ndim == 3:
        stack = masks
    else:
        items = list(masks)
        if not items:
            if shape is None:
                raise InputError(name, "no masks given and no image size to make an empty stack")
            return np.zeros((0, *shape), dtype=bool)
        for i, m in enumerate(items):
            if np.ndim(m) != 2:
                raise InputError(f"{name}[{i}]", f"mask must be (H, W), got shape {np.shape(m)}")
        shapes = {np.shape(m) for m in items}
        if len(shapes) != 1:
            raise InputError(name, f"masks have different sizes: {sorted(shapes)}")
        stack = np.stack([np.asarray(m) for m in items])
    if shape is not None and stack.shape[1:] != tuple(shape):
        raise InputError(name, f"masks are {stack.shape[1:]} but the image is {tuple(shape)}")
    if stack.dtype != bool:
        if not np.all(np.isin(stack, (0, 1))):
            raise InputError(name, f"masks must be boolean or 0/1, got dtype {stack.dtype} with other values")
        stack = stack.astype(bool)
    return stack


def as_depth(depth: Any, shape: tuple[int, int], name: str = "depth") -> np.ndarray:
    """``(H, W)`` float64 metres; non-finite or non-positive pixels are 'no measurement'."""
    arr = np.asarray(depth, dtype=np.float64)
    if arr.shape != tuple(shape):
        raise InputError(name, f"depth is {arr.shape} but the camera is {tuple(shape)} (H, W)")
    valid = np.isfinite(arr) & (arr > 0)
    if not valid.any():
        raise InputError(name, "depth has no valid (finite, positive) pixel")
    return arr


def check_pairs(pairs: Any, n_gt: int, n_recon: int, name: str = "pairs") -> list[tuple[int, int]]:
    """``[(gt_index, recon_index), ...]`` with every index in range (extra tuple fields ignored)."""
    out = []
    for k, p in enumerate(pairs):
        if len(p) < 2:
            raise InputError(f"{name}[{k}]", f"expected (gt_index, recon_index), got {p!r}")
        i, j = int(p[0]), int(p[1])
        if not 0 <= i < n_gt:
            raise InputError(f"{name}[{k}]", f"gt index {i} out of range for {n_gt} ground-truth objects")
        if not 0 <= j < n_recon:
            raise InputError(
                f"{name}[{k}]", f"recon index {j} out of range for {n_recon} reconstructed objects"
            )
        out.append((i, j))
    return out
