"""Antipodal grasp sampling, the GC metric, and robust grasps (collision-free in every sample).

**Sampler** (in the manner of Dex-Net 2.0, Mahler et al. 2017): draw a surface point ``c1``
(objects chosen uniformly, then a point uniform by area on the object), a closing direction
``v`` uniform in solid angle inside the friction cone of half-angle ``atan(mu)`` around the
inward normal ``-n1``, and cast a ray from ``c1`` along ``v`` through the same object (trimesh
with Embree, all hits). The second contact ``c2`` is the farthest surface crossing within the
gripper's reach (``max_opening - 2 clearance``); it must be a point where the ray leaves the
object with ``v`` inside the friction cone around its outward normal ``n2``
(``v . n2 >= cos atan(mu)``). The approach direction is uniform on the circle perpendicular to
``v``, and how deep the fingers reach past the contact line is uniform in
``[depth_min, depth_max]``. A candidate is kept if the gripper at that pose does not collide
with the scene it was sampled on.

The gripper model and the collision test are in :mod:`.collision`.

Not modelled: the closing motion (a third object between the open fingers but clear of them
does not count), the arm beyond the approach box, and grasp quality (only geometry is judged).

**GC**: of ``n_grasps`` (40) grasps sampled on the *reconstructed* scene and collision-free
there (reconstructed objects + the table), the percentage that collide with the *ground-truth*
scene (all GT objects **and the table**). Fewer than 40 may be found within the candidate
budget; the number found is always reported.

**Robust grasps**: grasps sampled on the top-1 reconstruction like GC's, but kept only where
they collide with none of ``N`` sampled scenes (:class:`AnyOfScenes`): a planner that does not
know what the camera missed takes only grasps that every plausible completion allows.
:func:`grasp_collision` scores them with ``sample_meshes``.

Units: metres; all poses in one frame (the camera frame in this project).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, model_validator

from scenecomplete.errors import BackendUnavailable, InputError
from scenecomplete.evaluation._checks import RngLike, as_meshes, as_plane, as_rng, count
from scenecomplete.evaluation.collision import CollisionScene, Grasps, GripperConfig, gripper_boxes
from scenecomplete.evaluation.surface import sample_surface

__all__ = ["AnyOfScenes", "CollisionScene", "GraspCollisionResult", "GraspSamplerConfig", "Grasps", "GripperConfig",
           "grasp_collision", "gripper_boxes", "robust_grasps", "sample_antipodal_grasps"]


class GraspSamplerConfig(BaseModel):
    """How antipodal grasps are sampled."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    friction_coef: float = Field(
        0.5, gt=0, description="Coulomb friction coefficient mu; cone half-angle atan(mu)."
    )
    n_grasps: int = Field(40, ge=1, description="Collision-free grasps wanted.")
    max_candidates: int = Field(6000, ge=1, description="Surface points tried before giving up.")
    batch_size: int = Field(512, ge=1, description="Candidates processed per vectorised round.")
    depth_min: float = Field(0.01, ge=0, description="Least finger reach past the contact line, m.")
    depth_max: float = Field(0.04, ge=0, description="Greatest finger reach past the contact line, m.")

    @model_validator(mode="after")
    def _depths(self) -> GraspSamplerConfig:
        if self.depth_max < self.depth_min:
            raise ValueError(f"depth_max {self.depth_max} < depth_min {self.depth_min}")
        return self


class AnyOfScenes:
    """Several collision scenes as one: a grasp collides if it collides with any of them."""

    def __init__(self, scenes: Sequence[CollisionScene]) -> None:
        if not scenes:
            raise InputError("scenes", "at least one scene is needed")
        self.scenes = list(scenes)

    def grasps_collide(self, grasps: Grasps, gripper: GripperConfig) -> np.ndarray:
        """``(G,)`` bool: which grasps touch at least one of the scenes."""
        hit = np.zeros(len(grasps), dtype=bool)
        for scene in self.scenes:
            alive = np.flatnonzero(~hit)
            if len(alive) == 0:
                break
            hit[alive] = scene.grasps_collide(grasps.take(alive), gripper)
        return hit


def robust_grasps(
    meshes: Sequence[trimesh.Trimesh],
    sample_meshes: Sequence[Sequence[trimesh.Trimesh]],
    table_plane: np.ndarray | None,
    *,
    gripper: GripperConfig | None = None,
    config: GraspSamplerConfig | None = None,
    rng: RngLike = 0,
) -> Grasps:
    """Up to ``config.n_grasps`` grasps on ``meshes`` (the top-1 scene) collision-free in it and
    in every scene of ``sample_meshes`` (each a list of placed closed meshes)."""
    plane = None if table_plane is None else as_plane(table_plane, "table_plane")
    scenes = [CollisionScene(as_meshes(m, "meshes", require_closed=False), plane) for m in (meshes, *sample_meshes)]
    return sample_antipodal_grasps(
        meshes, plane, gripper=gripper, config=config, rng=rng, collision_scene=AnyOfScenes(scenes),
        require_closed=False,
    )


def _perpendicular_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(N, 3)`` completing each unit ``v`` to a right-handed frame."""
    helper = np.where(np.abs(v[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(v, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(v, e1)


def _ray_intersector(mesh: trimesh.Trimesh):
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError as exc:  # pragma: no cover - embreex is a declared dependency
        raise BackendUnavailable("grasp sampling needs Embree ray casting: pip install embreex") from exc
    return RayMeshIntersector(mesh)


def sample_antipodal_grasps(
    meshes: Sequence[trimesh.Trimesh],
    table_plane: np.ndarray | None,
    *,
    gripper: GripperConfig | None = None,
    config: GraspSamplerConfig | None = None,
    rng: RngLike = 0,
    collision_scene: CollisionScene | AnyOfScenes | None = None,
    require_closed: bool = True,
) -> Grasps:
    """Up to ``config.n_grasps`` antipodal grasps on ``meshes`` that are collision-free there.

    See the module docstring for the sampling rule. Candidates are drawn in batches; the grasps
    returned are the first collision-free ones in draw order, so the result is a deterministic
    function of ``rng``.

    Args:
        meshes: the closed objects to grasp, in one frame, metres; at least one.
        table_plane: ``(4,)`` table plane (normal up) or None; grasps colliding with it are rejected.
        gripper: hand geometry.
        config: sampler settings.
        rng: seed or generator.
        collision_scene: a prepared :class:`CollisionScene` of the same meshes and table (to share),
            or a stricter one (:class:`AnyOfScenes` with the samples: robust grasps).
        require_closed: reject open or inward-wound meshes (contacts and containment need closed,
            outward surfaces).

    Returns:
        :class:`Grasps` with at most ``n_grasps`` entries (fewer if the budget ran out).
    """
    ms = as_meshes(meshes, "meshes", require_closed=require_closed)
    plane = None if table_plane is None else as_plane(table_plane, "table_plane")
    gripper = gripper or GripperConfig()
    config = config or GraspSamplerConfig()
    if config.depth_max >= gripper.finger_length:
        raise InputError("config.depth_max", f"must be < finger_length {gripper.finger_length}")
    gen = as_rng(rng)
    scene = collision_scene or CollisionScene(ms, plane)
    rays = [_ray_intersector(m) for m in ms]
    cos_cone = 1.0 / np.sqrt(1.0 + config.friction_coef**2)  # cos(atan(mu))
    reach = gripper.max_opening - 2 * gripper.clearance
    if reach <= 0:
        raise InputError("gripper.clearance", "2 x clearance leaves no opening for an object")
    found: list[Grasps] = []
    n_found = tried = 0
    while n_found < config.n_grasps and tried < config.max_candidates:
        k = min(config.batch_size, config.max_candidates - tried)
        tried += k
        cand = _antipodal_batch(ms, rays, k, gen, cos_cone, reach, gripper, config)
        if len(cand) == 0:
            continue
        ok = ~scene.grasps_collide(cand, gripper)
        if ok.any():
            good = cand.take(np.flatnonzero(ok)[: config.n_grasps - n_found])
            found.append(good)
            n_found += len(good)
    if not found:
        return Grasps.empty()
    return Grasps(
        *(
            np.concatenate(a)
            for a in zip(
                *((f.centres, f.rotations, f.openings, f.depths, f.contacts, f.object_index) for f in found),
                strict=True,
            )
        )
    )


def _antipodal_batch(
    meshes: list[trimesh.Trimesh],
    rays: list,
    k: int,
    gen: np.random.Generator,
    cos_cone: float,
    reach: float,
    gripper: GripperConfig,
    config: GraspSamplerConfig,
) -> Grasps:
    """``k`` candidate draws -> the antipodal ones among them (not yet collision-checked)."""
    obj = gen.integers(len(meshes), size=k)
    # All random numbers of the batch are drawn up front so the stream does not depend on
    # which candidates survive.
    cos_t = 1.0 - gen.random(k) * (1.0 - cos_cone)
    phi = gen.random(k) * 2 * np.pi
    psi = gen.random(k) * 2 * np.pi
    depth = config.depth_min + gen.random(k) * (config.depth_max - config.depth_min)
    out: list[tuple[np.ndarray, ...]] = []
    for o in range(len(meshes)):
        sel = np.flatnonzero(obj == o)
        if len(sel) == 0:
            continue
        s = sample_surface([meshes[o]], len(sel), gen)
        c1, n1 = s.points, s.normals
        inward = -n1
        e1, e2 = _perpendicular_basis(inward)
        sin_t = np.sqrt(np.maximum(0.0, 1 - cos_t[sel] ** 2))
        v = cos_t[sel, None] * inward + sin_t[:, None] * (
            np.cos(phi[sel])[:, None] * e1 + np.sin(phi[sel])[:, None] * e2
        )
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        eps = 1e-5
        origins = c1 + eps * v
        loc, ray_idx, tri_idx = rays[o].intersects_location(origins, v, multiple_hits=True)
        if len(loc) == 0:
            continue
        t = np.einsum("ij,ij->i", loc - origins[ray_idx], v[ray_idx])
        valid = (t > eps) & (t <= reach - eps)
        loc, ray_idx, tri_idx, t = loc[valid], ray_idx[valid], tri_idx[valid], t[valid]
        if len(t) == 0:
            continue
        # Farthest crossing within reach, per ray.
        order = np.lexsort((t, ray_idx))
        ray_sorted = ray_idx[order]
        last = order[np.r_[ray_sorted[1:] != ray_sorted[:-1], True]]
        r = ray_idx[last]
        n2 = meshes[o].face_normals[tri_idx[last]]
        vr = v[r]
        ok = np.einsum("ij,ij->i", vr, n2) >= cos_cone
        if not ok.any():
            continue
        r, last, vr = r[ok], last[ok], vr[ok]
        p1, p2 = c1[r], loc[last]
        width = np.linalg.norm(p2 - p1, axis=1)
        centre = (p1 + p2) / 2
        b1, b2 = _perpendicular_basis(vr)
        ang = psi[sel][r]
        approach = np.cos(ang)[:, None] * b1 + np.sin(ang)[:, None] * b2
        binormal = np.cross(approach, vr)
        rot = np.stack([approach, vr, binormal], axis=2)
        out.append(
            (
                sel[r],
                centre,
                rot,
                gripper.opening(width),
                depth[sel][r],
                np.stack([p1, p2], axis=1),
            )
        )
    if not out:
        return Grasps.empty()
    idx, centre, rot, opening, dep, contacts = (np.concatenate(a) for a in zip(*out, strict=True))
    order = np.argsort(idx, kind="stable")  # back to draw order
    return Grasps(centre[order], rot[order], opening[order], dep[order], contacts[order], obj[idx[order]])


@dataclass(frozen=True)
class GraspCollisionResult:
    """The GC metric of one scene.

    Attributes:
        gc: percentage (0-100) of the found grasps that collide with the ground-truth scene;
            NaN if no grasp was found.
        n_found: collision-free grasps found on the reconstruction (≤ ``n_requested``).
        n_requested: grasps asked for (40 in the paper).
        n_colliding: how many of the found grasps collide with the GT scene.
        grasps: the found grasps.
        colliding: ``(n_found,)`` bool, which of them collide with the GT scene.
    """

    gc: float
    n_found: int
    n_requested: int
    n_colliding: int
    grasps: Grasps
    colliding: np.ndarray


def grasp_collision(
    gt_meshes: Sequence[trimesh.Trimesh],
    recon_meshes: Sequence[trimesh.Trimesh],
    table_plane: np.ndarray,
    *,
    recon_table_plane: np.ndarray | None = None,
    gripper: GripperConfig | None = None,
    config: GraspSamplerConfig | None = None,
    rng: RngLike = 0,
    require_closed: bool = True,
    sample_meshes: Sequence[Sequence[trimesh.Trimesh]] | None = None,
) -> GraspCollisionResult:
    """GC: % of grasps planned on the reconstruction that collide with the ground-truth scene.

    Grasps are sampled on ``recon_meshes`` and must be collision-free against the
    reconstruction (all reconstructed objects + the table). Each is then tested against the
    ground-truth scene: **all GT objects and the table** (the half-space below
    ``table_plane``). ``GC = 100 * colliding / found``.

    Args:
        gt_meshes: GT objects placed in the camera frame, metres.
        recon_meshes: reconstructed objects in the same frame; at least one.
        table_plane: ``(4,)`` GT table plane ``n . x + d = 0``, normal pointing up.
        recon_table_plane: the table the reconstruction believes in (e.g. estimated from depth);
            defaults to ``table_plane``.
        gripper: hand geometry; config: sampler settings (``n_grasps`` = 40).
        rng: seed or generator.
        require_closed: reject open or inward-wound meshes.
        sample_meshes: sampled scenes (each a list of placed meshes): the grasps must also be
            collision-free in every one of them (:func:`robust_grasps`); None: GC as the paper's.
    """
    gt = as_meshes(gt_meshes, "gt_meshes", allow_empty=True, require_closed=require_closed)
    rec = as_meshes(recon_meshes, "recon_meshes", require_closed=require_closed)
    plane = as_plane(table_plane, "table_plane")
    rplane = plane if recon_table_plane is None else as_plane(recon_table_plane, "recon_table_plane")
    gripper = gripper or GripperConfig()
    config = config or GraspSamplerConfig()
    if sample_meshes is None:
        grasps = sample_antipodal_grasps(rec, rplane, gripper=gripper, config=config, rng=rng, require_closed=False)
    else:
        grasps = robust_grasps(rec, sample_meshes, rplane, gripper=gripper, config=config, rng=rng)
    colliding = CollisionScene(gt, plane).grasps_collide(grasps, gripper)
    n = len(grasps)
    k = int(colliding.sum())
    return GraspCollisionResult(
        gc=100.0 * k / n if n else float("nan"),
        n_found=n,
        n_requested=count(config.n_grasps, "config.n_grasps"),
        n_colliding=k,
        grasps=grasps,
        colliding=colliding,
    )
