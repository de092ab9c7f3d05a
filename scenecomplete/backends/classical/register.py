"""Classical 6-DoF registration of a metric mesh to the object's partial point cloud.

The partial cloud only covers the side of the object the camera saw. So a pose is judged by how
well the observed points lie on the mesh surface **visible from the camera under that pose**
(ray-cast from the camera; :mod:`scenecomplete.stages.pose_scoring`), and the final refinement aligns the points to that visible side
only: the unseen back of the mesh can neither pull the fit nor explain observed points.

Pipeline (per hypothesis):

1. Local starts: the initial pose; the initial pose turned about the table normal through the
   mesh's centre (objects on a table are mostly confused by a turn about the vertical); the
   initial pose flipped 180 degrees about each principal axis of the mesh. Each start is first
   moved so its visible side is centred on the observation. When the initial pose already
   reaches ``good_merit``, it is the only start.
2. Coarse stage for every start: point-to-point ICP (Open3D) of a sparse subset of the points
   against the whole mesh surface. Far from the optimum the current visible side is the wrong
   part of the mesh, and point-to-plane slides off when the matched surface is one or two planes.
3. Fine stages for the best few: ICP against the visible side, re-cast at every stage, with
   shrinking correspondence distances; point-to-plane (Tukey-robust) at the finest ones, with
   point-to-point as the fallback where point-to-plane is singular and jumps away.
4. Only if no local result reaches ``good_merit``: the same for the 24 axis-aligned
   orientations of the mesh's principal frame and the best poses of a global registration
   (FPFH features, RANSAC over feature correspondences).
5. The best pose wins by merit (fitness, less a penalty for visible surface lying where the
   depth image shows the camera saw empty space), then RMSE, then closeness to the initial pose,
   so a symmetric object keeps the pose it came with. The unrefined initial pose competes too,
   and a result with lower fitness than it is never accepted.

RANSAC is implemented here over Open3D's FPFH features rather than with Open3D's own RANSAC,
because that one draws from a process-global random generator (no per-call seed); here the
sampler is a local ``numpy`` generator seeded from the config, so a rerun gives the same pose.
FPFH is weak on the planar faces of boxes (measured: 2-3% of feature correspondences right on a
box or an L-block), which is why the principal orientations come first in the wider search.
"""

from __future__ import annotations

import functools
import itertools
from typing import ClassVar

import numpy as np
import open3d as o3d
from pydantic import Field
from scipy.spatial import cKDTree

from scenecomplete.geometry.render import MeshRaycaster
from scenecomplete.geometry.transforms import rotation_about_point
from scenecomplete.model import CameraIntrinsics, Pose
from scenecomplete.stages.contracts import GenerationInput, Registration
from scenecomplete.stages.pose_scoring import (
    PoseJudge,
    PoseScoring,
    ScoredPose,
    conservative_depth,
    prepare_observed,
    visible_side,
)
from scenecomplete.stages.registry import BackendConfig

_reg = o3d.pipelines.registration


class ClassicalRegisterConfig(BackendConfig):
    """Visible-side ICP from several starts; principal orientations and FPFH + RANSAC when those fail."""

    stage: ClassVar[str] = "register"
    name: ClassVar[str] = "classical"
    version: ClassVar[str] = "1"

    # Observation and scoring.
    voxel_size: float = Field(
        default=0.004,
        gt=0.0,
        description="Voxel size of the observed cloud and of the mesh samples ICP matches against, metres.",
    )
    # The pose score's own parameters, defined once in PoseScoring.
    max_points: int = PoseScoring.field("max_points")
    inlier_distance: float = PoseScoring.field("inlier_distance")
    judge_spacing: float = PoseScoring.field("judge_spacing")
    free_space_weight: float = PoseScoring.field("free_space_weight")
    free_space_margin: float = PoseScoring.field("free_space_margin")
    # A pose the generator placed.
    trusted_merit: float = Field(
        default=0.6,
        ge=0.0,
        le=1.0,
        description="An initial pose with at least this merit was placed by the generator (a metric shape built "
        "where it was seen): it is only refined, no other orientation is searched.",
    )
    refine_trusted: bool = Field(
        default=True, description="Refine a trusted initial pose by the fine ICP stages (False: keep it as given)."
    )
    # Starts.
    table_turns: int = Field(
        default=4, ge=1, description="Starts spread evenly in angle about the table normal (1: only the initial pose)."
    )
    principal_flips: bool = Field(
        default=True, description="Add starts flipped 180 degrees about each principal axis of the mesh."
    )
    good_merit: float = Field(
        default=0.95,
        ge=0.0,
        le=1.0,
        description="Merit (fitness less free-space penalty) that counts as explained; below it more starts are tried.",
    )
    principal_orientations: bool = Field(
        default=True,
        description="In the wider search, try all 24 axis-aligned orientations of the mesh's principal frame.",
    )
    global_starts: int = Field(
        default=2, ge=0, description="Best distinct RANSAC poses added to the wider search (0: no global registration)."
    )
    ransac_hypotheses: int = Field(default=3000, ge=10, description="RANSAC samples of 3 feature correspondences.")
    feature_voxel_factor: float = Field(
        default=2.0, gt=0.0, description="FPFH is computed on clouds downsampled to this many ICP voxels."
    )
    seed: int = Field(
        default=0, description="Seed of the RANSAC sampler (a local generator; the process state is never touched)."
    )
    # ICP.
    icp_distances: tuple[float, ...] = Field(
        default=(0.03, 0.012, 0.006),
        min_length=1,
        description="ICP stage correspondence distances, coarse to fine, metres (every start gets the first).",
    )
    icp_iterations: int = Field(default=25, ge=1, description="ICP iterations per stage at most.")
    coarse_points: int = Field(
        default=600, ge=10, description="Observed points used by the coarse ICP stage (a regular subset)."
    )
    refine_best: int = Field(
        default=3,
        ge=1,
        description="Starts per search refined by the fine ICP stages (the initial start always among the local ones).",
    )
    visible_side_below: float = Field(
        default=0.015,
        gt=0.0,
        description="ICP stages at or below this distance match only the visible side, coarser ones all of it, metres.",
    )
    point_to_plane_below: float = Field(
        default=0.01,
        gt=0.0,
        description="ICP stages at or below this distance use point-to-plane; coarser ones point-to-point, metres.",
    )
    # Choice.
    fitness_tie: float = Field(
        default=0.01,
        ge=0.0,
        description="Merit differences up to this count as ties, decided by RMSE.",
    )
    rmse_tie: float = Field(
        default=0.0003,
        ge=0.0,
        description="RMSE differences up to this (metres) count as ties, decided by closeness to the initial pose.",
    )

    def build(self) -> ClassicalRegistrar:
        return ClassicalRegistrar(self)

    def scoring(self) -> PoseScoring:
        """The pose score's parameters among these fields."""
        return PoseScoring.of(self)


class ClassicalRegistrar:
    """The ``register`` stage's classical backend (see the module docstring)."""

    def __init__(self, config: ClassicalRegisterConfig) -> None:
        self.config = config

    def register(self, request: GenerationInput, mesh, initial: Pose) -> Registration:
        """Pose of the metric mesh (object frame) in the camera frame."""
        return register_mesh(
            request.points,
            mesh,
            initial.as_matrix(),
            request.context.frame.intrinsics,
            request.context.table_plane,
            self.config,
            depth=request.context.frame.depth,
        )


def register_mesh(
    points: np.ndarray,
    mesh,
    initial: np.ndarray,
    intrinsics: CameraIntrinsics,
    table_plane: np.ndarray | None,
    config: ClassicalRegisterConfig,
    *,
    depth: np.ndarray | None = None,
) -> Registration:
    """Register ``mesh`` (object frame, metres) to ``(N, 3)`` camera-frame ``points``.

    Args:
        points: the object's partial cloud, camera frame, metres.
        mesh: closed trimesh in its object frame, metric.
        initial: ``(4, 4)`` camera-from-object starting pose.
        intrinsics: the camera that saw ``points`` (visibility is ray-cast through it).
        table_plane: ``(4,)`` plane ``n . x + d = 0`` (normal up) or None.
        config: parameters.
        depth: optional ``(H, W)`` frame depth, metres, 0 where invalid. With it, a pose whose
            visible surface lies where the camera saw empty space loses merit: the partial cloud
            alone cannot tell apart poses that differ only in the unseen part.
    """
    observed = prepare_observed(points, config.scoring())
    raycaster = MeshRaycaster(mesh)
    initial = np.asarray(initial, dtype=np.float64)
    seen_depth = None if depth is None else conservative_depth(np.asarray(depth), intrinsics)
    judge = PoseJudge(observed, raycaster, intrinsics, config.scoring(), seen_depth)

    kept_as_is = judge.score(initial, "initial (unrefined)")
    if kept_as_is.merit >= config.trusted_merit:
        # A pose the generator placed: the wide search is for shapes in an arbitrary frame, and
        # here it could only trade the generator's carved fit for a spurious one.
        best = kept_as_is
        near = tuple(d for d in config.icp_distances[1:] if d <= config.visible_side_below)
        if config.refine_trusted and near:
            moved = _refine(observed, raycaster, None, initial, intrinsics, near, config, centre=False)
            best = _choose([judge.score(moved, "initial (refined)"), kept_as_is], initial, config)
        return _no_worse_than(best, kept_as_is)
    search = functools.partial(
        _search,
        judge=judge,
        observed=observed,
        # The coarse stage only has to find the basin: a sparser cloud does that as well, faster.
        sparse=observed[:: max(1, int(np.ceil(len(observed) / config.coarse_points)))],
        raycaster=raycaster,
        whole_surface=_whole_surface(mesh, config.voxel_size),
        intrinsics=intrinsics,
        config=config,
    )
    # An initial pose that already explains the observation is only refined; otherwise the
    # local starts compete, and the wider search (costlier than all of them) runs only when no
    # local start explains the observation either.
    starts = _starts(initial, mesh, table_plane, config)
    if kept_as_is.merit >= config.good_merit:
        starts = starts[:1]
    refined = search(starts, keep_first=True)
    if max(r.merit for r in refined) < config.good_merit:
        wider = _principal_orientations(initial, mesh) if config.principal_orientations else []
        if config.global_starts > 0:
            wider += [(f"ransac{k}", pose) for k, pose in enumerate(_global_poses(observed, mesh, config))]
        if wider:
            refined += search(wider, keep_first=False)
    # The unrefined initial pose competes too: when refinement gains nothing beyond the ties,
    # the pose given is kept rather than one that drifted along a symmetry.
    return _no_worse_than(_choose(refined + [kept_as_is], initial, config), kept_as_is)


def _search(
    starts: list[tuple[str, np.ndarray]],
    keep_first: bool,
    *,
    judge: PoseJudge,
    observed: np.ndarray,
    sparse: np.ndarray,
    raycaster: MeshRaycaster,
    whole_surface: o3d.geometry.PointCloud,
    intrinsics: CameraIntrinsics,
    config: ClassicalRegisterConfig,
) -> list[ScoredPose]:
    """Coarse stage (on ``sparse``) for every start, fine stages (on ``observed``) for the most promising few."""
    coarse, fine = config.icp_distances[:1], config.icp_distances[1:]
    rough = [
        judge.score(_refine(sparse, raycaster, whole_surface, pose, intrinsics, coarse, config), name)
        for name, pose in starts
    ]
    if keep_first:
        # The initial start always goes on: a symmetric object has several equally good
        # poses, and the one nearest the given pose should be among the finalists.
        promising = [rough[0]] + sorted(rough[1:], key=lambda r: (-r.merit, r.rmse))[: config.refine_best - 1]
    else:
        promising = sorted(rough, key=lambda r: (-r.merit, r.rmse))[: config.refine_best]
    if not fine:
        return promising
    return [
        judge.score(
            _refine(observed, raycaster, whole_surface, r.camera_from_mesh, intrinsics, fine, config, centre=False),
            r.start,
        )
        for r in promising
    ]


def _whole_surface(mesh, voxel_size: float) -> o3d.geometry.PointCloud:
    """The mesh's whole surface as an oriented cloud at the registration's voxel size."""
    samples, sample_normals = _surface_samples(mesh, voxel_size)
    whole_surface = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    whole_surface.normals = o3d.utility.Vector3dVector(sample_normals)
    return whole_surface.voxel_down_sample(voxel_size)


def _no_worse_than(best: ScoredPose, kept_as_is: ScoredPose) -> Registration:
    """The registration of ``best``, or of the pose given when ``best`` fits fewer points."""
    if best.fitness < kept_as_is.fitness:
        best = kept_as_is
    return Registration(
        pose=Pose.from_matrix(_orthonormalise(best.camera_from_mesh)), fitness=best.fitness, rmse=best.rmse
    )


# ---------------------------------------------------------------------------- starts


def _starts(
    initial: np.ndarray, mesh, table_plane: np.ndarray | None, config: ClassicalRegisterConfig
) -> list[tuple[str, np.ndarray]]:
    """The local starts: the initial pose, turns about the table normal, principal-axis flips."""
    centre, axes = _principal_frame(mesh)
    centre_camera = initial[:3, :3] @ centre + initial[:3, 3]
    starts = [("initial", initial)]
    if table_plane is not None and config.table_turns > 1:
        up = np.asarray(table_plane[:3], dtype=np.float64)
        up = up / np.linalg.norm(up)
        for k in range(1, config.table_turns):
            turn = rotation_about_point(up, 2 * np.pi * k / config.table_turns, centre_camera)
            starts.append((f"turn{k}", turn @ initial))
    if config.principal_flips:
        for k, axis in enumerate(axes.T):
            starts.append((f"flip{k}", initial @ rotation_about_point(axis, np.pi, centre)))
    return starts


def _principal_orientations(initial: np.ndarray, mesh) -> list[tuple[str, np.ndarray]]:
    """The wider starts: every rotation that maps the mesh's principal axes onto themselves
    (the 24 rotations of a cube) except the identity and the half turns already in
    :func:`_starts`. Together they try every face of the object's bounding box as the one
    towards any direction, whatever the initial pose got wrong."""
    centre, axes = _principal_frame(mesh)
    found: list[tuple[str, np.ndarray]] = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            signed = np.zeros((3, 3))
            signed[range(3), order] = signs
            if np.linalg.det(signed) < 0 or np.allclose(np.abs(np.diag(signed)), 1.0):
                continue  # a reflection, or the identity or a half turn about one axis
            rotation = axes @ signed @ axes.T
            transform = np.eye(4)
            transform[:3, :3] = rotation
            transform[:3, 3] = centre - rotation @ centre
            found.append((f"orient{len(found)}", initial @ transform))
    return found


def _principal_frame(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface centre ``(3,)`` and principal axes (columns of a ``(3, 3)`` rotation)."""
    centres = np.asarray(mesh.triangles_center, dtype=np.float64)
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    weights = areas / max(areas.sum(), 1e-18)
    centre = weights @ centres
    spread = (centres - centre).T @ ((centres - centre) * weights[:, None])
    _, axes = np.linalg.eigh(spread)
    if np.linalg.det(axes) < 0:
        axes[:, 0] *= -1
    return centre, axes


# ---------------------------------------------------------------------------- refinement


def _refine(
    observed: np.ndarray,
    raycaster: MeshRaycaster,
    whole_surface: o3d.geometry.PointCloud | None,
    camera_from_mesh: np.ndarray,
    intrinsics: CameraIntrinsics,
    distances: tuple[float, ...],
    config: ClassicalRegisterConfig,
    *,
    centre: bool = True,
) -> np.ndarray:
    """ICP of the observed points onto the mesh, one stage per correspondence distance.

    Coarse stages match against the whole surface (``whole_surface``, mesh frame, with
    normals): far from the optimum the visible side of the current pose is the wrong part of the
    mesh and would hold the fit there. Fine stages match against the visible side only. With
    ``centre``, the start is first moved so its visible side is centred on the
    observation: a start is meant to try an orientation, and a translation error beyond the
    first ICP distance would waste it.
    """
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(observed))
    pose = camera_from_mesh.copy()
    if centre:
        points, _ = visible_side(raycaster, pose, intrinsics, config.voxel_size)
        if len(points):
            seen_centre = pose[:3, :3] @ points.mean(axis=0) + pose[:3, 3]
            pose[:3, 3] += observed.mean(axis=0) - seen_centre
    for distance in distances:
        if distance > config.visible_side_below:
            target = whole_surface
        else:
            points, normals = visible_side(raycaster, pose, intrinsics, config.voxel_size)
            if len(points) < 10:
                break  # the pose put the mesh out of view; the judge will score it as it is
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            target.normals = o3d.utility.Vector3dVector(normals)
        # ICP moves the source (observed, camera frame) onto the target (mesh frame), i.e. it
        # estimates mesh_from_camera; the pose is its inverse.
        for estimation in _estimations(distance, config):
            result = _reg.registration_icp(
                source,
                target,
                distance,
                np.linalg.inv(pose),
                estimation,
                _reg.ICPConvergenceCriteria(
                    relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=config.icp_iterations
                ),
            )
            moved = np.linalg.inv(result.transformation)
            # Point-to-plane is singular when the matched surface is one or two planes (it can
            # slide along them) and Open3D's solver then jumps far away; such a step is refused.
            if result.fitness > 0 and _plausible_step(pose, moved, raycaster.vertices.mean(axis=0), distance):
                pose = moved
                break
    return pose


def _estimations(distance: float, config: ClassicalRegisterConfig) -> list:
    """ICP estimators to try at one stage, preferred first (see ``point_to_plane_below``)."""
    point_to_point = _reg.TransformationEstimationPointToPoint()
    if distance > config.point_to_plane_below:
        return [point_to_point]
    return [_reg.TransformationEstimationPointToPlane(_reg.TukeyLoss(k=distance)), point_to_point]


def _plausible_step(before: np.ndarray, after: np.ndarray, centre: np.ndarray, distance: float) -> bool:
    """Whether one ICP stage moved the mesh by a believable amount: its centre by at most five
    correspondence distances and its orientation by at most 45 degrees."""
    shift = np.linalg.norm((after[:3, :3] - before[:3, :3]) @ centre + after[:3, 3] - before[:3, 3])
    cosine = (np.trace(before[:3, :3].T @ after[:3, :3]) - 1.0) / 2.0
    return bool(shift <= 5 * distance and cosine >= np.cos(np.radians(45.0)))


def _choose(scored: list[ScoredPose], initial: np.ndarray, config: ClassicalRegisterConfig) -> ScoredPose:
    """Best by merit (fitness less the free-space penalty), then RMSE, then closeness to the
    initial pose (ties per the config)."""
    best_merit = max(s.merit for s in scored)
    contenders = [s for s in scored if s.merit >= best_merit - config.fitness_tie]
    best_rmse = min(s.rmse for s in contenders)
    contenders = [s for s in contenders if s.rmse <= best_rmse + config.rmse_tie]
    return min(contenders, key=lambda s: _pose_distance(s.camera_from_mesh, initial))


def _pose_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (radians) plus translation (in units of 10 cm) between two poses."""
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(cosine, -1.0, 1.0)) + np.linalg.norm(a[:3, 3] - b[:3, 3]) / 0.1)


def _orthonormalise(transform: np.ndarray) -> np.ndarray:
    """Snap the rotation block to the nearest rotation (ICP output drifts in float precision)."""
    u, _, vt = np.linalg.svd(transform[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        u[:, -1] *= -1
        rotation = u @ vt
    fixed = transform.copy()
    fixed[:3, :3] = rotation
    fixed[3] = [0.0, 0.0, 0.0, 1.0]
    return fixed


# ---------------------------------------------------------------------------- global registration


def _global_poses(observed: np.ndarray, mesh, config: ClassicalRegisterConfig) -> list[np.ndarray]:
    """The best distinct camera-from-mesh poses of RANSAC over FPFH correspondences."""
    voxel = config.voxel_size * config.feature_voxel_factor
    observed_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(observed)).voxel_down_sample(voxel)
    # Mesh samples on a fixed barycentric sequence (trimesh's samplers draw from numpy's global
    # generator, which a library must not touch or depend on).
    samples, sample_normals = _surface_samples(mesh, voxel / 2)
    mesh_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    mesh_cloud.normals = o3d.utility.Vector3dVector(sample_normals)
    mesh_cloud = mesh_cloud.voxel_down_sample(voxel)
    mesh_cloud.normalize_normals()  # voxel averaging shortens them
    if len(observed_cloud.points) < 6 or len(mesh_cloud.points) < 6:
        return []
    # FPFH depends on the normals' signs: outward face normals on the mesh, and towards the
    # camera on the observation (the outside of a seen surface faces the camera).
    observed_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    observed_cloud.orient_normals_towards_camera_location(np.zeros(3))
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    observed_features = np.asarray(_reg.compute_fpfh_feature(observed_cloud, search).data).T
    mesh_features = np.asarray(_reg.compute_fpfh_feature(mesh_cloud, search).data).T
    observed_points = np.asarray(observed_cloud.points)
    mesh_points = np.asarray(mesh_cloud.points)

    # Correspondences: each observed feature's nearest mesh feature, kept when mutual.
    _, to_mesh = cKDTree(mesh_features).query(observed_features)
    _, to_observed = cKDTree(observed_features).query(mesh_features)
    mutual = to_observed[to_mesh] == np.arange(len(observed_points))
    source = mesh_points[to_mesh]
    target = observed_points
    if mutual.sum() >= 10:
        source, target = source[mutual], target[mutual]
    if len(source) < 3:
        return []

    rng = np.random.default_rng(config.seed)
    picks = rng.integers(0, len(source), size=(config.ransac_hypotheses, 3))
    picks = picks[(picks[:, 0] != picks[:, 1]) & (picks[:, 1] != picks[:, 2]) & (picks[:, 0] != picks[:, 2])]
    # Edge-length check (as Open3D's checker): a rigid motion keeps the triangle's side lengths.
    src_tri, tgt_tri = source[picks], target[picks]
    src_edges = np.linalg.norm(src_tri - np.roll(src_tri, 1, axis=1), axis=2)
    tgt_edges = np.linalg.norm(tgt_tri - np.roll(tgt_tri, 1, axis=1), axis=2)
    similar = np.all(np.minimum(src_edges, tgt_edges) >= 0.9 * np.maximum(src_edges, tgt_edges), axis=1)
    similar &= np.all(src_edges > voxel, axis=1)
    if not similar.any():
        return []
    rotations, translations = _kabsch(src_tri[similar], tgt_tri[similar])
    moved = np.einsum("bij,nj->bni", rotations, source) + translations[:, None, :]
    inliers = (np.linalg.norm(moved - target[None], axis=2) < 1.5 * voxel).sum(axis=1)

    poses: list[np.ndarray] = []
    for index in np.argsort(-inliers):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotations[index], translations[index]
        if all(_pose_distance(pose, other) > 0.3 for other in poses):
            poses.append(pose)
        if len(poses) == config.global_starts:
            break
    return poses


def _kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched least-squares rigid fits: ``(B, 3, 3)`` rotations and ``(B, 3)`` translations
    taking each ``(B, n, 3)`` source triangle onto its target."""
    source_centre = source.mean(axis=1, keepdims=True)
    target_centre = target.mean(axis=1, keepdims=True)
    covariance = np.einsum("bni,bnj->bij", source - source_centre, target - target_centre)
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    correction = np.tile(np.eye(3), (len(source), 1, 1))
    correction[:, 2, 2] = sign
    rotations = np.einsum("bij,bjk,bkl->bil", vt.transpose(0, 2, 1), correction, u.transpose(0, 2, 1))
    translations = target_centre[:, 0] - np.einsum("bij,bj->bi", rotations, source_centre[:, 0])
    return rotations, translations


def _surface_samples(mesh, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 3)`` points about ``spacing`` apart on the surface and their ``(M, 3)`` face normals."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    corners = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    per_face = np.maximum(1, np.round(areas / spacing**2)).astype(int)
    # Barycentric points of a fixed low-discrepancy sequence per face.
    total = int(per_face.sum())
    face_index = np.repeat(np.arange(len(faces)), per_face)
    offset = np.arange(total) - np.repeat(np.cumsum(per_face) - per_face, per_face)
    a = (offset * 0.7548776662466927 + 0.5) % 1.0
    b = (offset * 0.5698402909980532 + 0.5) % 1.0
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    tri = corners[face_index]
    points = tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals, dtype=np.float64)[face_index]
