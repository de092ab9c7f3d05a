"""Synthetic RGB-D tabletop frames for the classical enumerate/segment tests.

A table and a few trimesh primitives are ray-cast with Open3D at RealSense-like resolution and
intrinsics, Lambert-shaded, and given RealSense-like depth noise (sigma 1-3 mm growing with
depth, 1 mm quantisation, dropout at depth discontinuities). Ground truth: visible masks from
the hit geometry ids and the table plane in the camera frame.

Shared by the classical backends' tests (``from tests.backends.classical.tabletop_scenes import
...``): keep ``Primitive``, ``look_at`` and ``render``'s keywords stable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from scenecomplete.geometry.transforms import look_at
from scenecomplete.model import CameraIntrinsics, RGBDFrame

CAMERA = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)


@dataclass(frozen=True)
class Primitive:
    """One object resting on the table (world frame: table top z = 0, z up, metres)."""

    kind: str  # "box" | "cylinder" | "sphere" | "bowl"
    size: tuple[float, ...]  # box (dx, dy, dz); cylinder and bowl (radius, height); sphere (radius,)
    xy: tuple[float, float]
    colour: tuple[int, int, int]
    colour_name: str
    yaw_deg: float = 0.0

    def mesh(self) -> trimesh.Trimesh:
        if self.kind == "box":
            mesh = trimesh.creation.box(extents=self.size)
            lift = self.size[2] / 2
        elif self.kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=self.size[0], height=self.size[1], sections=64)
            lift = self.size[1] / 2
        elif self.kind == "bowl":
            # A bowl of radius r and height h: a 4 mm wall on a 15 mm foot, its profile swept round z.
            radius, height = self.size
            wall = 0.004
            t = np.linspace(0.0, 1.0, 12)
            outer = np.column_stack([0.45 * radius + 0.55 * radius * t, height * t**1.5])
            inner = np.column_stack([outer[::-1, 0] - wall, np.maximum(outer[::-1, 1], 0.015)])
            inner[-1, 0] = 0.0
            profile = np.vstack([[[0.0, 0.0]], outer, inner])
            mesh = trimesh.creation.revolve(profile, sections=64)
            lift = 0.0
        elif self.kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=self.size[0])
            lift = self.size[0]
        else:
            raise ValueError(self.kind)
        transform = trimesh.transformations.rotation_matrix(np.radians(self.yaw_deg), [0, 0, 1])
        transform[:3, 3] = [self.xy[0], self.xy[1], lift]
        mesh.apply_transform(transform)
        return mesh


@dataclass(eq=False)
class SyntheticScene:
    frame: RGBDFrame
    masks: np.ndarray  # (K, H, W) bool visible masks, in object order
    table_plane: np.ndarray | None  # (4,) camera frame, normal up
    objects: list[Primitive] = field(default_factory=list)


def render(
    objects: list[Primitive],
    rng: np.random.Generator,
    *,
    table: bool = True,
    table_colour: tuple[int, int, int] = (150, 120, 90),
    extra_meshes: list[tuple[trimesh.Trimesh, tuple[int, int, int]]] = (),
    eye: tuple[float, float, float] = (0.0, -0.36, 0.44),
    target: tuple[float, float, float] = (0.0, 0.06, 0.0),
    noise: bool = True,
    camera_to_world: np.ndarray | None = None,
) -> SyntheticScene:
    """Ray-cast a tabletop; ``extra_meshes`` (world frame) are rendered but are not objects."""
    pose = look_at(np.array(eye), np.array(target)) if camera_to_world is None else camera_to_world
    world_to_camera = np.linalg.inv(pose)
    meshes: list[tuple[trimesh.Trimesh, tuple[int, int, int]]] = [(p.mesh(), p.colour) for p in objects]
    meshes += list(extra_meshes)
    if table:
        slab = trimesh.creation.box(extents=(1.4, 1.2, 0.03))
        slab.apply_translation([0.0, 0.15, -0.015])
        meshes.append((slab, table_colour))

    scene = o3d.t.geometry.RaycastingScene()
    for mesh, _ in meshes:
        placed = mesh.copy()
        placed.apply_transform(world_to_camera)
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(placed.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(placed.faces, np.uint32)),
        )
    v, u = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width]
    directions = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones(u.shape)], -1)
    rays = np.concatenate([np.zeros_like(directions), directions], -1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hits["t_hit"].numpy()
    ids = hits["geometry_ids"].numpy().astype(np.int64)
    hit = np.isfinite(t_hit)
    ids[~hit] = -1
    depth = np.where(hit, t_hit, 0.0)  # the direction has z = 1, so t is the depth

    normals = hits["primitive_normals"].numpy()
    normals = np.where((np.einsum("hwc,hwc->hw", normals, directions) > 0)[..., None], -normals, normals)
    light = np.array([0.3, -0.6, -0.75])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(normals @ light, 0.0, 1.0)
    albedo = np.zeros((*depth.shape, 3))
    for index, (_, colour) in enumerate(meshes):
        albedo[ids == index] = colour
    rgb = albedo * shade[..., None]
    rgb[~hit] = 30.0

    if noise:
        rgb += rng.normal(0.0, 2.0, rgb.shape)
        sigma = np.clip(0.001 + 0.004 * (depth - 0.4), 0.001, 0.003)
        noisy = depth + rng.normal(0.0, 1.0, depth.shape) * sigma
        noisy = np.round(noisy * 1000.0) / 1000.0  # uint16 millimetres
        jump = np.zeros(depth.shape, bool)
        dz_u = np.abs(np.diff(depth, axis=1)) > 0.01
        dz_v = np.abs(np.diff(depth, axis=0)) > 0.01
        jump[:, 1:] |= dz_u
        jump[:, :-1] |= dz_u
        jump[1:] |= dz_v
        jump[:-1] |= dz_v
        drop = jump & (rng.random(depth.shape) < 0.5)
        depth = np.where(hit & ~drop, noisy, 0.0)
    rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)

    masks = np.stack([ids == index for index in range(len(objects))]) if objects else np.zeros((0, *depth.shape), bool)
    plane = None
    if table:
        up_camera = world_to_camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
        plane = np.concatenate([up_camera, [float(np.array([0.0, 0.0, 1.0]) @ pose[:3, 3])]])
    frame = RGBDFrame(scene_id="synthetic", rgb=rgb, depth=depth.astype(np.float32), intrinsics=CAMERA)
    return SyntheticScene(frame=frame, masks=masks, table_plane=plane, objects=list(objects))


# --------------------------------------------------------------------------- named scenes

RED_BOX = Primitive("box", (0.07, 0.05, 0.10), (-0.10, 0.05), (200, 30, 30), "red")
BLUE_CYLINDER = Primitive("cylinder", (0.035, 0.12), (-0.03, 0.05), (40, 70, 200), "blue")  # touches the red box
YELLOW_BOX = Primitive("box", (0.06, 0.06, 0.14), (0.10, 0.14), (220, 200, 40), "yellow", yaw_deg=20.0)
GREEN_SPHERE = Primitive("sphere", (0.04,), (0.09, 0.02), (40, 160, 60), "green")  # in front of the yellow box


def cluttered_scene(rng: np.random.Generator) -> SyntheticScene:
    """Four objects: a red box and a blue cylinder touching side by side, a green ball in front
    of (occluding) a tall yellow box."""
    return render([RED_BOX, BLUE_CYLINDER, YELLOW_BOX, GREEN_SPHERE], rng)


def flush_boxes_scene(rng: np.random.Generator) -> SyntheticScene:
    """Two boxes of equal depth pushed together: their front faces are one plane, so only the
    colour tells them apart."""
    return render(
        [
            Primitive("box", (0.08, 0.06, 0.09), (-0.04, 0.05), (200, 30, 30), "red"),
            Primitive("box", (0.06, 0.06, 0.12), (0.03, 0.05), (40, 70, 200), "blue"),
        ],
        rng,
    )


def empty_table_scene(rng: np.random.Generator) -> SyntheticScene:
    return render([], rng)


def no_plane_scene(rng: np.random.Generator) -> SyntheticScene:
    """A large ball filling the view, no table: nothing planar to find."""
    ball = trimesh.creation.icosphere(subdivisions=5, radius=0.4)
    ball.apply_translation([0.0, 0.0, 0.8])
    return render([], rng, table=False, extra_meshes=[(ball, (200, 120, 40))], camera_to_world=np.eye(4))


def wall_scene(rng: np.random.Generator) -> SyntheticScene:
    """The red box and blue cylinder on a table that stands against a green wall (the wall's
    face on the table's far edge), seen from low enough that the wall fills the top of the view."""
    wall = trimesh.creation.box(extents=(2.0, 0.02, 0.8))
    wall.apply_translation([0.0, 0.76, 0.1])
    return render([RED_BOX, BLUE_CYLINDER], rng, target=(0.0, 0.3, 0.0), extra_meshes=[(wall, (90, 140, 90))])
