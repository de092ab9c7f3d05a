"""Antipodal grasp sampling, a parallel-jaw collision model, and the GC metric.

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

**Gripper** (in the manner of graspnetAPI's model-free collision detector): in the grasp frame
(x = approach, y = closing axis, z = x × y; origin at the midpoint of the contacts) the hand is
four boxes: two fingers (``finger_length`` along x, ``finger_thickness`` along y,
``finger_width`` along z) whose inner faces sit ``clearance`` outside each contact, reaching
``depth`` past the origin along +x; a palm of ``palm_depth`` behind the fingers spanning both
fingers' outer faces; and an approach box of ``approach_length`` behind the palm with the palm's
cross-section, standing for the volume the hand sweeps while approaching (graspnetAPI's
"shifting" region). Defaults are Franka-Hand-like (0.08 m maximal opening).

**Collision test** (exact for closed meshes, up to float32 rounding ~1e-6 m): a box collides
with a mesh if the mesh surface crosses it or the box lies wholly inside it. Surface crossing is
decided by subdivision on Open3D closest-point queries: if the surface point nearest the box
centre lies in the box, they overlap; if it is farther than the box's circumradius, no surface
touches the box; otherwise the box is halved along its longest axis and both halves are asked
again. After ``_MAX_SPLITS`` levels the few undecided sub-boxes go to an exact triangle-box
separating-axis test (Akenine-Möller 2001: 3 box axes, the triangle normal, 9 edge cross
products) on the triangles a k-d-tree query leaves near them. If no surface crosses a box, it
is wholly inside or wholly outside each closed mesh, so one inside test of its centre decides.
Touching counts as a collision. Both paths are checked against a linear-programming
intersection test in the tests. The table is a half-space: a box collides with it if any of its
8 corners lies below the plane ``n . x + d = 0`` (normal pointing up, away from the table) by
more than 1e-9 m; the table is taken as infinite in extent. A candidate is tested box by box
(palm, approach box, fingers), stopping at the first collision.

Not modelled: the closing motion (a third object between the open fingers but clear of them
does not count), the arm beyond the approach box, and grasp quality (only geometry is judged).

**GC**: of ``n_grasps`` (40) grasps sampled on the *reconstructed* scene and collision-free
there (reconstructed objects + the table), the percentage that collide with the *ground-truth*
scene (all GT objects **and the table**). Fewer than 40 may be found within the candidate
budget; the number found is always reported.

Units: metres; all poses in one frame (the camera frame in this project).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial import cKDTree

from scenecomplete.errors import BackendUnavailable, InputError
from scenecomplete.evaluation._checks import RngLike, as_meshes, as_plane, as_rng, count
from scenecomplete.evaluation.surface import sample_surface
from scenecomplete.evaluation.volume import MeshOccupancy

_TABLE_TOL = 1e-9
_PAIR_CHUNK = 100_000
_MAX_SPLITS = 12
"""Subdivision levels of the closest-point test before the exact SAT takes the leftovers."""
_FREE_TOL = 1e-6
"""Metres added to a box's circumradius before calling it free (float32 closest points)."""


class GripperConfig(BaseModel):
    """Parallel-jaw gripper geometry (metres), Franka-Hand-like defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_opening: float = Field(0.08, gt=0, description="Largest distance between the finger inner faces.")
    finger_length: float = Field(0.05, gt=0, description="Finger extent along the approach axis.")
    finger_width: float = Field(0.02, gt=0, description="Finger extent along the binormal (pad width).")
    finger_thickness: float = Field(0.01, gt=0, description="Finger extent along the closing axis.")
    palm_depth: float = Field(
        0.02, gt=0, description="Palm extent along the approach axis, behind the fingers."
    )
    approach_length: float = Field(
        0.05, ge=0, description="Length of the swept approach box behind the palm (0 disables it)."
    )
    clearance: float = Field(0.005, ge=0, description="Gap between each contact and its finger's inner face.")

    def opening(self, contact_width: np.ndarray) -> np.ndarray:
        """Finger opening (m) used for a grasp whose contacts are ``contact_width`` apart."""
        return np.asarray(contact_width) + 2 * self.clearance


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


@dataclass(frozen=True)
class Grasps:
    """A set of ``G`` parallel-jaw grasps.

    Attributes:
        centres: ``(G, 3)`` grasp-frame origins (midpoint of the contacts), metres.
        rotations: ``(G, 3, 3)`` columns = approach (x), closing axis (y), binormal (z).
        openings: ``(G,)`` finger inner-face distance, metres.
        depths: ``(G,)`` how far the fingertips reach past the contact line along x, metres.
        contacts: ``(G, 2, 3)`` the two contact points, metres (``NaN`` for hand-made grasps).
        object_index: ``(G,)`` the object the grasp was sampled on (-1 if none).
    """

    centres: np.ndarray
    rotations: np.ndarray
    openings: np.ndarray
    depths: np.ndarray
    contacts: np.ndarray
    object_index: np.ndarray

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def contact_widths(self) -> np.ndarray:
        """``(G,)`` distance between the two contacts, metres."""
        return np.linalg.norm(self.contacts[:, 1] - self.contacts[:, 0], axis=1)

    def take(self, index: np.ndarray) -> Grasps:
        """The grasps selected by an index or bool array."""
        return Grasps(
            *(
                np.asarray(a)[index]
                for a in (
                    self.centres,
                    self.rotations,
                    self.openings,
                    self.depths,
                    self.contacts,
                    self.object_index,
                )
            )
        )

    @classmethod
    def empty(cls) -> Grasps:
        return cls(
            np.zeros((0, 3)),
            np.zeros((0, 3, 3)),
            np.zeros(0),
            np.zeros(0),
            np.zeros((0, 2, 3)),
            np.zeros(0, dtype=int),
        )

    @classmethod
    def from_poses(
        cls, centres: np.ndarray, rotations: np.ndarray, openings: np.ndarray, depths: np.ndarray
    ) -> Grasps:
        """Hand-made grasps (no contacts): ``(G, 3)``, ``(G, 3, 3)``, ``(G,)``, ``(G,)``."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        g = len(c)
        return cls(
            c,
            np.asarray(rotations, dtype=np.float64).reshape(g, 3, 3),
            np.broadcast_to(np.asarray(openings, dtype=np.float64), (g,)).copy(),
            np.broadcast_to(np.asarray(depths, dtype=np.float64), (g,)).copy(),
            np.full((g, 2, 3), np.nan),
            np.full(g, -1),
        )


def gripper_boxes(grasps: Grasps, gripper: GripperConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gripper's boxes for each grasp, in the scene frame.

    Box order per grasp: left finger (-y), right finger (+y), palm, approach box (omitted when
    ``approach_length == 0``).

    Returns:
        centres ``(G, K, 3)``, rotations ``(G, 3, 3)`` (shared by a grasp's boxes, the grasp
        frame) and half-extents ``(G, K, 3)``, metres; ``K`` is 4 (or 3).
    """
    g = len(grasps)
    L, t, w = gripper.finger_length, gripper.finger_thickness, gripper.finger_width
    d = grasps.depths
    half_open = grasps.openings / 2
    x_f = d - L / 2  # finger centre along x
    x_p = d - L - gripper.palm_depth / 2
    y_outer = half_open + t
    local_c = [
        np.stack([x_f, -(half_open + t / 2), np.zeros(g)], axis=1),
        np.stack([x_f, half_open + t / 2, np.zeros(g)], axis=1),
        np.stack([x_p, np.zeros(g), np.zeros(g)], axis=1),
    ]
    local_h = [
        np.stack([np.full(g, L / 2), np.full(g, t / 2), np.full(g, w / 2)], axis=1),
        np.stack([np.full(g, L / 2), np.full(g, t / 2), np.full(g, w / 2)], axis=1),
        np.stack([np.full(g, gripper.palm_depth / 2), y_outer, np.full(g, w / 2)], axis=1),
    ]
    if gripper.approach_length > 0:
        x_a = d - L - gripper.palm_depth - gripper.approach_length / 2
        local_c.append(np.stack([x_a, np.zeros(g), np.zeros(g)], axis=1))
        local_h.append(
            np.stack([np.full(g, gripper.approach_length / 2), y_outer, np.full(g, w / 2)], axis=1)
        )
    lc = np.stack(local_c, axis=1)  # (G, K, 3)
    centres = grasps.centres[:, None, :] + np.einsum("gij,gkj->gki", grasps.rotations, lc)
    return centres, grasps.rotations, np.stack(local_h, axis=1)


def _box_triangle_overlap(v: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Separating-axis test of triangles against origin-centred axis-aligned boxes.

    Args:
        v: ``(P, 3, 3)`` triangle vertices in each box's frame.
        h: ``(P, 3)`` box half-extents.

    Returns:
        ``(P,)`` bool, True where triangle and box overlap (touching included).
    """
    # Box face axes.
    sep = np.any((v.min(axis=1) > h) | (v.max(axis=1) < -h), axis=1)
    e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)  # (P, 3, 3)
    # Triangle normal.
    n = np.cross(e[:, 0], e[:, 1])
    sep |= np.abs(np.einsum("pi,pi->p", n, v[:, 0])) > np.einsum("pi,pi->p", np.abs(n), h)
    # Edge cross products e_k x f_j, k box axis, j triangle edge.
    zeros = np.zeros_like(e[..., 0])
    fx, fy, fz = e[..., 0], e[..., 1], e[..., 2]
    axes = np.concatenate(
        [
            np.stack([zeros, -fz, fy], axis=-1),  # x × f
            np.stack([fz, zeros, -fx], axis=-1),  # y × f
            np.stack([-fy, fx, zeros], axis=-1),  # z × f
        ],
        axis=1,
    )  # (P, 9, 3)
    p = np.einsum("pai,pvi->pav", axes, v)  # (P, 9, 3)
    r = np.einsum("pai,pi->pa", np.abs(axes), h)
    sep |= np.any((p.min(axis=2) > r) | (p.max(axis=2) < -r), axis=1)
    return ~sep


class CollisionScene:
    """Closed meshes plus an optional table half-space, prepared for many box queries.

    Args:
        meshes: closed meshes in one frame, metres (may be empty).
        table_plane: ``(4,)`` plane ``n . x + d = 0`` with ``n`` pointing up (away from the table),
            or None for no table. Everything below the plane is table.
    """

    def __init__(self, meshes: Sequence[trimesh.Trimesh], table_plane: np.ndarray | None = None) -> None:
        self.meshes = as_meshes(meshes, "meshes", allow_empty=True)
        self.table_plane = None if table_plane is None else as_plane(table_plane, "table_plane")
        self._occ = [MeshOccupancy(m) for m in self.meshes]
        if self.meshes:
            self._tri = np.concatenate([np.asarray(m.triangles, dtype=np.float64) for m in self.meshes])
            cen = self._tri.mean(axis=1)
            self._rad = np.linalg.norm(self._tri - cen[:, None, :], axis=2).max(axis=1)
            self._cen = cen
            self._tree = cKDTree(cen)
            self._rmax = float(self._rad.max())
            self._closest = o3d.t.geometry.RaycastingScene()
            for m in self.meshes:
                self._closest.add_triangles(
                    o3d.core.Tensor(np.ascontiguousarray(m.vertices, dtype=np.float32)),
                    o3d.core.Tensor(np.ascontiguousarray(m.faces, dtype=np.uint32)),
                )

    def boxes_collide(self, centres: np.ndarray, rotations: np.ndarray, half: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: which oriented boxes touch or overlap the scene.

        Args:
            centres: ``(B, 3)`` box centres, metres.
            rotations: ``(B, 3, 3)`` box axes as columns.
            half: ``(B, 3)`` half-extents along those axes, metres.
        """
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        h = np.asarray(half, dtype=np.float64).reshape(-1, 3)
        hit = np.zeros(len(c), dtype=bool)
        if len(c) == 0:
            return hit
        if self.table_plane is not None:
            signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))  # (8, 3)
            corners = c[:, None, :] + np.einsum("bij,bkj->bki", R, signs[None] * h[:, None, :])
            hit |= np.any(corners @ self.table_plane[:3] + self.table_plane[3] < -_TABLE_TOL, axis=1)
        if not self.meshes:
            return hit
        todo = np.flatnonzero(~hit)
        hit[todo] = self._surface_hit(c[todo], R[todo], h[todo])
        # No surface crosses the remaining boxes: each lies wholly inside or outside each mesh.
        todo = np.flatnonzero(~hit)
        for occ in self._occ:
            if len(todo) == 0:
                break
            inside = occ.contains(c[todo])
            hit[todo[inside]] = True
            todo = todo[~inside]
        return hit

    def _surface_hit(self, c: np.ndarray, R: np.ndarray, h: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: does any mesh surface cross each box (closest-point subdivision, then SAT)."""
        out = np.zeros(len(c), dtype=bool)
        owner = np.arange(len(c))
        for _ in range(_MAX_SPLITS):
            if len(owner) == 0:
                return out
            query = o3d.core.Tensor(np.ascontiguousarray(c, dtype=np.float32))
            q = self._closest.compute_closest_points(query)["points"].numpy().astype(np.float64)
            diff = q - c
            # The surface point nearest the centre lies in the box: certain overlap.
            inbox = np.all(np.abs(np.einsum("pji,pj->pi", R, diff)) <= h, axis=1)
            out[owner[inbox]] = True
            # No surface within the box's circumsphere: certainly free.
            near = np.linalg.norm(diff, axis=1) <= np.linalg.norm(h, axis=1) + _FREE_TOL
            keep = near & ~inbox & ~out[owner]
            owner, c, R, h = owner[keep], c[keep], R[keep], h[keep]
            # Undecided: halve each along its longest axis.
            rows = np.arange(len(h))
            ax = np.argmax(h, axis=1)
            h = h.copy()
            h[rows, ax] /= 2
            off = R[rows, :, ax] * h[rows, ax][:, None]
            owner = np.concatenate([owner, owner])
            c = np.concatenate([c - off, c + off])
            R = np.concatenate([R, R])
            h = np.concatenate([h, h])
        if len(owner):
            live = ~out[owner]
            res = self._triangles_hit(c[live], R[live], h[live])
            out[owner[live][res]] = True
        return out

    def _triangles_hit(self, c: np.ndarray, R: np.ndarray, h: np.ndarray) -> np.ndarray:
        out = np.zeros(len(c), dtype=bool)
        if len(c) == 0:
            return out
        lists = self._tree.query_ball_point(c, np.linalg.norm(h, axis=1) + self._rmax)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        if lens.sum() == 0:
            return out
        box = np.repeat(np.arange(len(c)), lens)
        tri = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
        for s in range(0, len(box), _PAIR_CHUNK):
            b, t = box[s : s + _PAIR_CHUNK], tri[s : s + _PAIR_CHUNK]
            keep = ~out[b]
            b, t = b[keep], t[keep]
            # Enlarged-box test on centroids, in each box's frame.
            lc = np.einsum("pji,pj->pi", R[b], self._cen[t] - c[b])
            near = np.all(np.abs(lc) <= h[b] + self._rad[t][:, None], axis=1)
            b, t = b[near], t[near]
            if len(b) == 0:
                continue
            v = np.einsum("pji,pvj->pvi", R[b], self._tri[t] - c[b][:, None, :])  # (P, 3, 3) local
            vin = np.any(np.all(np.abs(v) <= h[b][:, None, :], axis=2), axis=1)
            out[b[vin]] = True
            rest = ~vin & ~out[b]
            if rest.any():
                ov = _box_triangle_overlap(v[rest], h[b[rest]])
                out[b[rest][ov]] = True
        return out

    def grasps_collide(self, grasps: Grasps, gripper: GripperConfig) -> np.ndarray:
        """``(G,)`` bool: which grasps' gripper boxes touch or overlap the scene."""
        if len(grasps) == 0:
            return np.zeros(0, dtype=bool)
        centres, rot, half = gripper_boxes(grasps, gripper)
        alive = np.arange(len(grasps))
        # Palm and approach box first: they reject most candidates, so fewer finger tests.
        for k in (2, 3, 0, 1) if centres.shape[1] == 4 else (2, 0, 1):
            hit = self.boxes_collide(centres[alive, k], rot[alive], half[alive, k])
            alive = alive[~hit]
            if len(alive) == 0:
                break
        out = np.ones(len(grasps), dtype=bool)
        out[alive] = False
        return out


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
    collision_scene: CollisionScene | None = None,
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
        collision_scene: a prepared :class:`CollisionScene` of the same meshes and table (to share).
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
                *((f.centres, f.rotations, f.openings, f.depths, f.contacts, f.object_index) for f in found)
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
    idx, centre, rot, opening, dep, contacts = (np.concatenate(a) for a in zip(*out))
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
    """
    gt = as_meshes(gt_meshes, "gt_meshes", allow_empty=True, require_closed=require_closed)
    rec = as_meshes(recon_meshes, "recon_meshes", require_closed=require_closed)
    plane = as_plane(table_plane, "table_plane")
    rplane = plane if recon_table_plane is None else as_plane(recon_table_plane, "recon_table_plane")
    gripper = gripper or GripperConfig()
    config = config or GraspSamplerConfig()
    grasps = sample_antipodal_grasps(
        rec, rplane, gripper=gripper, config=config, rng=rng, require_closed=False
    )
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
