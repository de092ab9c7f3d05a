"""How well a pose of a mesh explains an object's partial cloud: the score every registrar uses.

A pose is judged by how well the observed points lie on the mesh surface **visible from the
camera under that pose** (ray-cast from the camera): the unseen back of the mesh can neither
pull the fit nor explain observed points. The classical registrar ranks its candidates by this
score and FoundationPose's result is reported by it, so registrations from either backend are
comparable and selection weighs them alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from scenecomplete.errors import SceneCompleteError
from scenecomplete.geometry.render import MeshRaycaster
from scenecomplete.model import CameraIntrinsics


class PoseScoring(BaseModel):
    """Parameters of the pose score (registrar configs carry them as their own fields)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_size: float = Field(default=0.004, gt=0.0, description="Voxel size of the observed cloud, metres.")
    max_points: int = Field(
        default=1500, ge=50, description="Observed points kept after voxel downsampling (a regular subset beyond this)."
    )
    inlier_distance: float = Field(
        default=0.005,
        gt=0.0,
        description="An observed point this close to the mesh's visible surface is an inlier (fitness, RMSE), metres.",
    )
    judge_spacing: float = Field(
        default=0.002,
        gt=0.0,
        description="Spacing of the visible-side samples that fitness and RMSE are measured against, metres.",
    )
    free_space_weight: float = Field(
        default=1.0,
        ge=0.0,
        description="Merit lost per unit share of visible mesh surface lying in seen-empty space (needs depth).",
    )
    free_space_margin: float = Field(
        default=0.01,
        ge=0.0,
        description="A surface point this far in front of the measured depth is in seen-empty space, metres.",
    )

    @classmethod
    def field(cls, name: str) -> Any:
        """One scoring field as a registrar config's own field (its default, bounds and description).

        Typed ``Any``, as pydantic's ``Field`` is, so that it can stand as a field's default."""
        return cls.model_fields[name]

    @classmethod
    def of(cls, config: BaseModel) -> "PoseScoring":
        """The scoring fields of a registrar's config (one that has them all as fields)."""
        return cls(**{name: getattr(config, name) for name in cls.model_fields if name in type(config).model_fields})


class RegistrationError(SceneCompleteError, RuntimeError):
    """The partial cloud is too small or degenerate to register a mesh against."""


@dataclass(frozen=True)
class ScoredPose:
    """One candidate pose and how well it explains the observation."""

    camera_from_mesh: np.ndarray
    fitness: float
    rmse: float
    start: str
    free_space: float = 0.0  # share of the visible surface lying where the camera saw empty space
    merit: float = 0.0  # fitness less the free-space penalty: what candidates are ranked by


def score_pose(
    points: np.ndarray,
    mesh,
    camera_from_mesh: np.ndarray,
    intrinsics: CameraIntrinsics,
    scoring: PoseScoring,
) -> tuple[float, float]:
    """``(fitness, rmse)`` of a pose, as the registrars judge their candidates.

    Fitness is the share of the (voxel-downsampled) observed points within ``inlier_distance``
    of the part of the mesh surface the camera sees under the pose; RMSE (metres) is over
    those inliers.
    """
    judged = PoseJudge(prepare_observed(points, scoring), MeshRaycaster(mesh), intrinsics, scoring, None).score(
        np.asarray(camera_from_mesh, dtype=np.float64), "given"
    )
    return judged.fitness, judged.rmse


def prepare_observed(points: np.ndarray, scoring: PoseScoring) -> np.ndarray:
    """``(M, 3)`` the finite observed points, voxel-downsampled and capped at ``max_points``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) < 10:
        raise RegistrationError(f"the partial cloud has {len(points)} valid points; at least 10 are needed")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    reduced = np.asarray(cloud.voxel_down_sample(scoring.voxel_size).points)
    if len(reduced) > scoring.max_points:
        # A regular stride keeps the spatial spread and, unlike a random subset, is reproducible.
        reduced = reduced[:: int(np.ceil(len(reduced) / scoring.max_points))]
    if np.linalg.matrix_rank(reduced - reduced.mean(axis=0), tol=1e-6) < 2:
        raise RegistrationError("the partial cloud is degenerate (all points on a line)")
    return reduced


def visible_side(
    raycaster: MeshRaycaster, camera_from_mesh: np.ndarray, intrinsics: CameraIntrinsics, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mesh-frame points and normals of the surface the camera sees under a pose.

    The camera is coarsened so neighbouring rays land about ``spacing`` metres apart on the
    object: enough samples for ICP, few enough to cost a millisecond.
    """
    centre = camera_from_mesh[:3, :3] @ raycaster.vertices.mean(axis=0) + camera_from_mesh[:3, 3]
    depth = max(float(centre[2]), 1e-3)
    factor = float(np.clip(depth / (spacing * intrinsics.fx), 0.05, 1.0))
    camera = intrinsics.scaled(factor) if factor < 1.0 else intrinsics
    view = raycaster.render(camera, camera_from_mesh)
    v, u = np.nonzero(view.mask)
    if len(v) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    z = view.depth[v, u].astype(np.float64)
    points_camera = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=1)
    rotation, translation = camera_from_mesh[:3, :3], camera_from_mesh[:3, 3]
    points_mesh = (points_camera - translation) @ rotation
    normals_mesh = view.normals[v, u].astype(np.float64) @ rotation
    return points_mesh, normals_mesh


class PoseJudge:
    """Fitness and RMSE of a pose: observed points explained by the mesh surface the camera sees.

    The visible side is ray-cast densely (``judge_spacing`` apart); an observed point's distance
    to it is the point-to-plane distance to its nearest visible sample, plus whatever in-plane
    offset the sampling cannot account for. Self-occlusion, the mesh's back and thin parts are
    then handled exactly, which a closest-point query on the whole mesh would not do.
    """

    def __init__(
        self,
        observed: np.ndarray,
        raycaster: MeshRaycaster,
        intrinsics: CameraIntrinsics,
        scoring: PoseScoring,
        seen_depth: np.ndarray | None = None,
    ) -> None:
        self.observed = observed
        self.raycaster = raycaster
        self.intrinsics = intrinsics
        self.scoring = scoring
        self.seen_depth = seen_depth

    def score(self, camera_from_mesh: np.ndarray, start: str) -> ScoredPose:
        spacing = self.scoring.judge_spacing
        points, normals = visible_side(self.raycaster, camera_from_mesh, self.intrinsics, spacing)
        if len(points) == 0:
            return ScoredPose(camera_from_mesh, 0.0, float("inf"), start, 1.0, -self.scoring.free_space_weight)
        distance = self._distances(camera_from_mesh, points, normals)
        inlier = distance <= self.scoring.inlier_distance
        fitness = float(inlier.mean())
        rmse = float(np.sqrt(np.mean(distance[inlier] ** 2))) if inlier.any() else float("inf")
        free_space = self._free_space(camera_from_mesh, points)
        merit = fitness - self.scoring.free_space_weight * free_space
        return ScoredPose(camera_from_mesh, fitness, rmse, start, free_space, merit)

    def _free_space(self, camera_from_mesh: np.ndarray, points: np.ndarray) -> float:
        """Share of the visible samples that the camera saw past (0 without a depth image)."""
        if self.seen_depth is None:
            return 0.0
        placed = points @ camera_from_mesh[:3, :3].T + camera_from_mesh[:3, 3]
        k = self.intrinsics
        z = np.maximum(placed[:, 2], 1e-6)
        u = np.floor(k.fx * placed[:, 0] / z + k.cx + 0.5).astype(np.int64)
        v = np.floor(k.fy * placed[:, 1] / z + k.cy + 0.5).astype(np.int64)
        inside = (placed[:, 2] > 1e-6) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        seen = np.zeros(len(placed))
        seen[inside] = self.seen_depth[v[inside], u[inside]]
        known = seen > 0
        if not known.any():
            return 0.0
        return float(np.mean(seen[known] > z[known] + self.scoring.free_space_margin))

    def _distances(self, camera_from_mesh: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``(N,)`` distance of each observed point to the visible samples' surface, metres."""
        spacing = self.scoring.judge_spacing
        rotation, translation = camera_from_mesh[:3, :3], camera_from_mesh[:3, 3]
        in_mesh = (self.observed - translation) @ rotation
        _, nearest = cKDTree(points).query(in_mesh)
        offset = in_mesh - points[nearest]
        along_normal = np.abs(np.einsum("ij,ij->i", offset, normals[nearest]))
        in_plane = np.sqrt(np.maximum(0.0, np.einsum("ij,ij->i", offset, offset) - along_normal**2))
        # A sample stands for the surface within about half a spacing around it.
        return np.sqrt(along_normal**2 + np.maximum(0.0, in_plane - 0.5 * spacing) ** 2)


def conservative_depth(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """``(H, W)`` float32: each pixel's nearest valid depth in its 3x3 neighbourhood (0: none).

    Free-space tests use it so that a surface just beside a silhouette is not called empty
    because the ray next to it reached the far background.
    """
    if depth.shape != intrinsics.shape:
        raise ValueError(f"depth shape {depth.shape} does not match the camera {intrinsics.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    far = np.where(valid, depth, np.inf).astype(np.float32)
    nearest = cv2.erode(far, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return np.where(valid & np.isfinite(nearest), nearest, 0.0).astype(np.float32)
