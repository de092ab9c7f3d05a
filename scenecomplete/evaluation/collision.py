"""The parallel-jaw gripper model and its collision test against closed meshes and a table.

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

Units: metres; all poses in one frame (the camera frame in this project).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from scenecomplete.evaluation._checks import as_meshes, as_plane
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
