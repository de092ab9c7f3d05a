"""Where the benchmark's camera stands: the D435 colour camera, views on a sphere around the
clutter, and the choice of azimuth and layout that hides the most while keeping every object
in view (step 3 of :mod:`scenecomplete.benchmark.scenes`)."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from scenecomplete.benchmark.placement import object_body
from scenecomplete.benchmark.render import SceneRaycaster, visible_fractions
from scenecomplete.benchmark.scene_config import VIEWS, SceneConfig
from scenecomplete.geometry.transforms import look_at, yaw
from scenecomplete.model import CameraIntrinsics


def d435_colour_intrinsics(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """The RealSense D435 colour camera at ``width x height`` (640x480: ``fx = fy = 615``).

    The sensor's modes are scaled crops of one 1920x1080 image, so the focal length scales with
    the height (1280x720: 922.5) and the principal point is taken at the image centre.
    """
    focal = 615.0 * height / 480.0
    return CameraIntrinsics(fx=focal, fy=focal, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)


def camera_on_sphere(target: np.ndarray, elevation_deg: float, azimuth_deg: float, distance_m: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world pose at the given elevation, azimuth and distance from ``target``."""
    elevation, azimuth = math.radians(elevation_deg), math.radians(azimuth_deg)
    offset = distance_m * np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )
    return look_at(np.asarray(target) + offset, target, roll_rad=math.radians(roll_deg))


def table_plane_in_camera(camera_to_world: np.ndarray) -> np.ndarray:
    """``(4,)`` the world plane ``z = 0`` (normal up) as ``n . x + d = 0`` in the camera frame."""
    rotation, origin = camera_to_world[:3, :3], camera_to_world[:3, 3]
    normal = rotation.T @ np.array([0.0, 0.0, 1.0])
    return np.array([*normal, float(origin[2])])


def _table_mesh(config: SceneConfig, table_to_world: np.ndarray | None = None) -> trimesh.Trimesh:
    sx, sy = config.table_size_m
    table = trimesh.creation.box(extents=(sx, sy, config.table_thickness_m))
    table.apply_translation((0.0, 0.0, -config.table_thickness_m / 2.0))
    if table_to_world is not None:
        table.apply_transform(table_to_world)
    return table


def _floor_mesh(config: SceneConfig, centre_world: np.ndarray) -> trimesh.Trimesh:
    """A 12 m square slab whose top is ``floor_drop_m`` below the table top: far enough that
    every view that passes the table's edge ends on it."""
    floor = trimesh.creation.box(extents=(12.0, 12.0, 0.02))
    floor.apply_translation((float(centre_world[0]), float(centre_world[1]), -config.floor_drop_m - 0.01))
    return floor


def _view_kind(config: SceneConfig, seed: int) -> str:
    """The scene's kind of view (one of :data:`VIEWS`); one draw per scene, not per layout, from
    its own generator so the oblique camera's draws stay as they were."""
    if config.camera == "oblique":
        return "oblique"
    weights = np.asarray(config.view_weights, dtype=np.float64)
    return VIEWS[int(np.random.default_rng([seed, 5]).choice(len(VIEWS), p=weights / weights.sum()))]


def _edge_table_pose(
    vertices_world: np.ndarray, target: np.ndarray, azimuth_deg: float, config: SceneConfig, rng: np.random.Generator
) -> np.ndarray:
    """``(4, 4)`` table pose whose +x edge lies a margin beyond the clutter, seen from ``azimuth_deg``.

    The camera at that azimuth looks along ``-(cos, sin)``; the table is turned so that its +x
    side faces that way and shifted so its edge is ``table_edge_margin_m`` beyond the farthest
    object vertex, and it stays centred across the view, so every object still stands on it.
    """
    away = math.radians(azimuth_deg) + math.pi
    direction = np.array([math.cos(away), math.sin(away)])
    reach = float(np.max((vertices_world[:, :2] - target[:2]) @ direction))
    edge = reach + float(rng.uniform(*config.table_edge_margin_m))
    pose = yaw(away)
    pose[:2, 3] = target[:2] + direction * (edge - config.table_size_m[0] / 2.0)
    return pose


def choose_camera(
    placements: list[tuple[str, np.ndarray, tuple[int, ...]]],
    intrinsics: CameraIntrinsics,
    config: SceneConfig,
    seed: int,
    attempt: int,
) -> tuple[float, SceneRaycaster, tuple[np.ndarray, float, float, float, np.ndarray], tuple[str, np.ndarray]]:
    """Step 3 of the module docstring.

    Returns:
        ``(least_visible_fraction, raycaster, (camera_to_world, elevation_deg, azimuth_deg,
        distance_m, target), (view, table_to_world))``, the fraction measured on the
        low-resolution preview.
    """
    meshes_world, normals_world = [], []
    for name, transform, _ in placements:
        mesh = object_body(name).mesh.copy()
        mesh.apply_transform(transform)
        meshes_world.append(mesh)
        normals_world.append(object_body(name).corner_normals @ transform[:3, :3].T)
    view = _view_kind(config, seed)
    rng = np.random.default_rng([seed, 1, attempt])
    all_vertices = np.concatenate([m.vertices for m in meshes_world])
    target = 0.5 * (all_vertices.min(axis=0) + all_vertices.max(axis=0))
    radius = float(np.max(np.linalg.norm(all_vertices - target, axis=1)))
    half_fov = min(
        math.atan2(intrinsics.width / 2.0, intrinsics.fx), math.atan2(intrinsics.height / 2.0, intrinsics.fy)
    )
    fit_distance = radius * config.view_margin / math.sin(half_fov)
    low_distance, high_distance = config.camera_distance_m
    elevation_range = {
        "oblique": config.camera_elevation_deg,
        "top_down": config.top_down_elevation_deg,
        "table_edge": config.table_edge_elevation_deg,
    }[view]
    elevation = float(rng.uniform(*elevation_range))
    distance = float(rng.uniform(max(low_distance, min(fit_distance, high_distance)), high_distance))
    roll = float(rng.uniform(*config.camera_roll_deg))
    first_azimuth = float(rng.uniform(0.0, 360.0))
    candidates = max(1, config.camera_candidates)
    if view == "table_edge":
        # A fan around facing the edge head-on: further round, the edge leaves the view.
        spread = config.table_edge_azimuth_deg
        offsets = np.linspace(-spread, spread, candidates) if candidates > 1 else np.zeros(1)
        azimuths = [float(first_azimuth + offset) % 360.0 for offset in offsets]
        table_to_world = _edge_table_pose(all_vertices, target, first_azimuth, config, rng)
    else:
        azimuths = [(first_azimuth + 360.0 * k / candidates) % 360.0 for k in range(candidates)]
        table_to_world = np.eye(4)
    floor = _floor_mesh(config, target) if config.camera == "varied" else None
    raycaster = SceneRaycaster(
        meshes_world,
        _table_mesh(config, table_to_world if view == "table_edge" else None),
        corner_normals_world=normals_world,
        floor_mesh_world=floor,
    )
    preview = intrinsics.scaled(min(1.0, 96.0 / intrinsics.width))
    best: tuple[tuple[bool, float, float], float] | None = None
    for azimuth in azimuths:
        pose = camera_on_sphere(target, elevation, azimuth, distance, roll)
        hits = raycaster.cast(pose, preview)
        visible = hits.instance[None] == np.arange(len(placements), dtype=np.int16)[:, None, None]
        amodal = raycaster.amodal_masks(pose, preview) | visible
        fractions = visible_fractions(visible, amodal)
        least = float(fractions.min())
        # Views where every object is visible enough beat the others; among those, the most
        # occlusion wins; among the others, the least hidden worst object.
        enough = least >= config.min_visible_fraction
        score = (enough, float(np.mean(1.0 - fractions)) if enough else least, least)
        if best is None or score > best[0]:
            best = (score, azimuth)
    assert best is not None
    (_, _, least), azimuth = best
    camera_to_world = camera_on_sphere(target, elevation, azimuth, distance, roll)
    return least, raycaster, (camera_to_world, elevation, azimuth, distance, target), (view, table_to_world)
