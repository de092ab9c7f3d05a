"""Procedural tabletop clutter of YCB objects, rendered like a wrist-mounted RealSense D435.

:func:`generate_scene` builds one scene from an integer seed, deterministically:

1. **Objects.** 3-8 models are drawn without replacement: first a YCB *family* (the number
   prefix, so the ten 065 cups count once), then a variant in it. Models larger than
   :attr:`SceneConfig.max_model_extent_m` are left out of the default pool.
2. **Placement** (world frame, table top at ``z = 0``, clutter around the origin). Objects are
   dropped one by one. A candidate is one of the model's stable resting orientations
   (:func:`~scenecomplete.benchmark.ycb.ycb_stable_poses`, drawn by probability) with a random
   yaw, at an XY next to, overlapping or on top of an object already placed. It is then
   *settled* quasi-statically:

   * lowered along ``-z`` until its first contact with the table or a placed object: vertical
     rays from its probe points (vertices and edge midpoints) down onto the placed objects,
     and from their probe points up onto it, give the exact drop distance for every probe;
   * the contacts within 1 mm form the support polygon; if the centre of mass lies over it the
     object is at rest, otherwise it is tipped about the support point or edge nearest to the
     centre of mass (a few degrees, halving the step when it rocks back) and dropped again,
     which makes objects lean on, or lie across, others and the table;
   * it is rejected if the tilt from its stable pose exceeds 60 degrees, if it does not come
     to rest within 30 steps, if it leaves the table or the clutter radius, if it would rest
     on an object that itself rests on another (at most two levels: no towers that bury what
     is under them), or if it penetrates another object by more than 1 mm (probe points of
     each inside the other: Open3D ray-parity occupancy, then the distance of those inside).
     After 10 rejected candidates the next model of the shuffled pool is tried instead.

   Sliding and friction are not modelled (contacts are assumed to hold), so a rest state means
   static equilibrium with high friction. Placement offsets are drawn so that objects touch
   (the XY hulls just meet), overlap (the newcomer lands on and leans against the other) or
   stack, which packs them so that they occlude each other. Probes are vertices and edge
   midpoints, so contacts are exact at those points and penetration between them stays below
   the mesh resolution (measured: none above 0.01 mm on 20k surface samples per object over
   the 20 default scenes).
3. **Camera.** Looking at the centre of the clutter from elevation 30-80 degrees (uniform) and
   distance 0.4-0.9 m (uniform, raised where needed so the clutter's bounding sphere fits in
   the view), with a small roll, as a wrist camera would. The azimuth is the one of six evenly
   spaced candidates (random offset) whose low-resolution render hides the most of the objects
   on average while each keeps at least 15% visible. When no azimuth gives that, the layout
   is redrawn (up to three layouts, derived seeds; the one whose least visible object is
   most visible is kept). Intrinsics are the D435 colour camera's at
   640x480 (``fx = fy = 615``, principal point at the centre), scaled for other resolutions
   (1280x720: ``fx = 922.5``). With :attr:`SceneConfig.camera` ``"varied"`` each scene first
   draws its kind of view: this oblique one, a near top-down one (elevation 70-90 degrees), or
   a *table-edge* view, low (25-45 degrees) and looking across the clutter at the table's edge
   a few centimetres beyond it, with the floor 0.7 m below in view; a floor is rendered and
   the table is moved (not resized) so that its edge lies there, the azimuths tried stay within
   30 degrees of head-on to it, and the same bounding-sphere fit keeps the objects in view.
4. **Rendering** (:mod:`scenecomplete.benchmark.render`): exact depth, instance ids, visible and
   amodal masks, normals, and a shaded colour image with one named colour per object, or, with
   :attr:`SceneConfig.appearance` ``"printed"``, that colour overprinted with seeded labels,
   stripes, text and cap colours (:mod:`scenecomplete.benchmark.appearance`).
5. **Sensor noise** (:mod:`scenecomplete.benchmark.noise`) on the depth, and mild Gaussian
   noise on the colour image.

Every random draw comes from generators seeded by ``(seed, stage)``, so changing the camera or
noise settings does not move the objects, and the appearance (its own stage) changes colours
only: masks, poses and depth are the same for ``"flat"`` and ``"printed"``.

:func:`write_scene_bop` and :func:`write_benchmark_set` store scenes as a BOP dataset (one BOP
scene folder per generated scene, image 0), plus a ``scenecomplete_benchmark.json`` per scene
folder with what BOP has no field for: the seed, the colour names, categories, support
relations, the table plane and the camera placement.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from scenecomplete.benchmark.appearance import printed_texture
from scenecomplete.benchmark.camera import (
    camera_on_sphere,
    choose_camera,
    d435_colour_intrinsics,
    table_plane_in_camera,
)
from scenecomplete.benchmark.noise import apply_depth_noise
from scenecomplete.benchmark.placement import object_body, place_objects
from scenecomplete.benchmark.render import PALETTE, render_scene
from scenecomplete.benchmark.scene_config import APPEARANCES, CAMERAS, TABLE_ID, VIEWS, SceneConfig
from scenecomplete.benchmark.ycb import (
    load_ycb_model,
    ycb_category,
    ycb_display_name,
    ycb_model_path,
    ycb_obj_id,
)
from scenecomplete.errors import ConfigError
from scenecomplete.geometry.transforms import rigid_inverse
from scenecomplete.model import (
    CameraIntrinsics,
    GroundTruth,
    GroundTruthObject,
    Pose,
    RGBDFrame,
    SceneSample,
)

DEFAULT_SEEDS: tuple[int, ...] = tuple(range(20))
"""Seeds of the default benchmark set: 20 scenes."""

BENCHMARK_SIDECAR = "scenecomplete_benchmark.json"
"""Per-scene file, next to BOP's ``scene_gt.json``, with what BOP has no field for."""



# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One object of a generated scene.

    Attributes:
        name: YCB model name (``"006_mustard_bottle"``).
        obj_id: integer id (:func:`~scenecomplete.benchmark.ycb.ycb_obj_id`).
        category: shape category (:data:`~scenecomplete.benchmark.ycb.CATEGORIES`).
        colour_name: the base colour it was rendered with (a key of
            :data:`~scenecomplete.benchmark.render.PALETTE`).
        colour_rgb: that colour, 0-255.
        object_to_world: ``(4, 4)`` pose in the world frame (table top at ``z = 0``), metres.
        pose: object-to-camera pose, metres.
        supported_by: what it rests on: :data:`TABLE_ID` and/or indices of other objects.
        visible_mask: ``(H, W)`` bool, where it is the first surface seen.
        amodal_mask: ``(H, W)`` bool, its silhouette ignoring occluders.
        visible_fraction: visible / amodal pixel count.
    """

    name: str
    obj_id: int
    category: str
    colour_name: str
    colour_rgb: tuple[int, int, int]
    object_to_world: np.ndarray
    pose: Pose
    supported_by: tuple[int, ...]
    visible_mask: np.ndarray
    amodal_mask: np.ndarray
    visible_fraction: float

    @property
    def prompt(self) -> str:
        """A short description like the enumerate stage produces: ``"red mustard bottle"``."""
        return f"{self.colour_name} {ycb_display_name(self.name)}"

    def mesh(self) -> trimesh.Trimesh:
        """The closed model in its object frame, metres (a fresh copy)."""
        return load_ycb_model(self.name)

    def mesh_in_world(self) -> trimesh.Trimesh:
        mesh = self.mesh()
        mesh.apply_transform(self.object_to_world)
        return mesh

    def mesh_in_camera(self) -> trimesh.Trimesh:
        mesh = self.mesh()
        mesh.apply_transform(self.pose.as_matrix())
        return mesh


@dataclass(frozen=True, eq=False)
class GeneratedScene:
    """A generated scene with its rendered observation and exact ground truth.

    Attributes:
        seed: the seed it was generated from.
        intrinsics: the camera.
        camera_to_world: ``(4, 4)`` camera pose (OpenCV frame) in the world frame.
        camera_elevation_deg: angle of the camera above the table plane, seen from the target.
        camera_azimuth_deg: direction of the camera around the target, from world +x.
        camera_distance_m: distance from the camera to ``look_at_world``.
        look_at_world: ``(3,)`` the clutter centre the camera looks at.
        table_plane_camera: ``(4,)`` plane ``n . x + d = 0`` of the table top in the camera
            frame, ``n`` unit and pointing up (towards the camera side).
        table_size_m: table top extent along its own x and y.
        objects: the objects, in placement order.
        rgb: ``(H, W, 3)`` uint8 colour image (with colour noise).
        depth: ``(H, W)`` float32 metres as the simulated sensor returns it, 0 = no return.
        depth_exact: ``(H, W)`` float32 exact depth, 0 where no surface.
        normals: ``(H, W, 3)`` float32 camera-frame normals facing the camera, 0 where no surface.
        instance: ``(H, W)`` int16 object index, -1 table, -3 floor, -2 nothing.
        timings_s: seconds spent in ``placement``, ``camera``, ``render``, ``noise``.
        camera_view: the kind of view, one of :data:`VIEWS`.
        appearance: the object appearance, one of :data:`APPEARANCES`.
        table_to_world: ``(4, 4)`` pose of the table top's centre (a yaw and a shift in the
            plane ``z = 0``; identity unless a table-edge view moved it).
    """

    seed: int
    intrinsics: CameraIntrinsics
    camera_to_world: np.ndarray
    camera_elevation_deg: float
    camera_azimuth_deg: float
    camera_distance_m: float
    look_at_world: np.ndarray
    table_plane_camera: np.ndarray
    table_size_m: tuple[float, float]
    objects: tuple[SceneObject, ...]
    rgb: np.ndarray
    depth: np.ndarray
    depth_exact: np.ndarray
    normals: np.ndarray
    instance: np.ndarray
    timings_s: dict[str, float]
    camera_view: str = "oblique"
    appearance: str = "flat"
    table_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def scene_id(self) -> str:
        return f"synthetic-{self.seed:06d}"

    @property
    def world_to_camera(self) -> np.ndarray:
        return rigid_inverse(self.camera_to_world)

    def to_sample(self) -> SceneSample:
        """The scene as a dataset reader would yield it: the noisy frame and its ground truth."""
        frame = RGBDFrame(
            scene_id=self.scene_id,
            rgb=self.rgb.copy(),
            depth=self.depth.copy(),
            intrinsics=self.intrinsics,
            source=f"generate_scene(seed={self.seed})",
        )
        objects = [
            GroundTruthObject(
                object_id=obj.obj_id,
                instance_id=index,
                name=obj.name,
                pose=obj.pose,
                mesh_source=str(ycb_model_path(obj.name)),
                mesh_unit_scale=1.0,
                visible_mask=obj.visible_mask,
                amodal_mask=obj.amodal_mask,
                visible_fraction=obj.visible_fraction,
            )
            for index, obj in enumerate(self.objects)
        ]
        return SceneSample(
            frame=frame,
            ground_truth=GroundTruth(objects=objects, table_plane=self.table_plane_camera.copy()),
            dataset="scenecomplete-benchmark",
        )

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable description (no images): what :data:`BENCHMARK_SIDECAR` stores."""
        return {
            "seed": self.seed,
            "scene_id": self.scene_id,
            "intrinsics": self.intrinsics.model_dump(),
            "camera_to_world": self.camera_to_world.tolist(),
            "camera_elevation_deg": self.camera_elevation_deg,
            "camera_azimuth_deg": self.camera_azimuth_deg,
            "camera_distance_m": self.camera_distance_m,
            "look_at_world": self.look_at_world.tolist(),
            "table_plane_camera": self.table_plane_camera.tolist(),
            "table_size_m": list(self.table_size_m),
            "table_to_world": self.table_to_world.tolist(),
            "camera_view": self.camera_view,
            "appearance": self.appearance,
            "objects": [
                {
                    "name": obj.name,
                    "obj_id": obj.obj_id,
                    "category": obj.category,
                    "colour_name": obj.colour_name,
                    "colour_rgb": list(obj.colour_rgb),
                    "prompt": obj.prompt,
                    "object_to_world": obj.object_to_world.tolist(),
                    "supported_by": list(obj.supported_by),
                    "visible_fraction": obj.visible_fraction,
                }
                for obj in self.objects
            ],
        }


# --------------------------------------------------------------------------------------------
# The generator


def generate_scene(
    seed: int,
    n_objects: int | None = None,
    resolution: tuple[int, int] = (640, 480),
    config: SceneConfig | None = None,
) -> GeneratedScene:
    """One deterministic tabletop scene with its rendered RGB-D observation.

    Args:
        seed: everything follows from it (placement, camera, colours, noise).
        n_objects: object count; drawn from ``config.n_objects_range`` when None.
        resolution: ``(width, height)`` of the images (D435 colour intrinsics scaled to it).
        config: generation settings.

    Returns:
        The scene; see :class:`GeneratedScene`.
    """
    config = config or SceneConfig()
    if config.appearance not in APPEARANCES:
        raise ConfigError(f"appearance must be one of {', '.join(APPEARANCES)}, got {config.appearance!r}")
    if config.camera not in CAMERAS:
        raise ConfigError(f"camera must be one of {', '.join(CAMERAS)}, got {config.camera!r}")
    width, height = resolution
    intrinsics = d435_colour_intrinsics(width, height)
    timings: dict[str, float] = {}

    if n_objects is None:
        low, high = config.n_objects_range
        n_objects = int(np.random.default_rng([seed, 3]).integers(low, high + 1))
    if n_objects < 1:
        raise ValueError(f"a scene needs at least one object, got n_objects={n_objects}")
    placements, raycaster, (camera_to_world, elevation, azimuth, distance, target), (view_kind, table_to_world) = (
        _best_layout(seed, n_objects, config, intrinsics, timings)
    )

    started = time.perf_counter()
    colour_rng = np.random.default_rng([seed, 2])
    colour_names = list(PALETTE)
    picks = colour_rng.permutation(len(colour_names))
    colours = [colour_names[picks[i % len(colour_names)]] for i in range(len(placements))]
    textures = _printed_textures(placements, colours, seed) if config.appearance == "printed" else None
    view = render_scene(
        raycaster,
        camera_to_world,
        intrinsics,
        [PALETTE[c] for c in colours],
        table_seed=int(colour_rng.integers(2**31)),
        object_textures=textures,
    )
    timings["render"] = time.perf_counter() - started

    started = time.perf_counter()
    depth, rgb = _sensor_noise(view, intrinsics, seed, config)
    timings["noise"] = time.perf_counter() - started

    objects = _scene_objects(placements, colours, view, rigid_inverse(camera_to_world))
    for array in (rgb, depth, view.depth, view.normals, view.instance, view.visible_masks, view.amodal_masks):
        array.setflags(write=False)  # ground truth is shared by reference; nobody edits it
    return GeneratedScene(
        seed=seed,
        intrinsics=intrinsics,
        camera_to_world=camera_to_world,
        camera_elevation_deg=elevation,
        camera_azimuth_deg=azimuth,
        camera_distance_m=distance,
        look_at_world=target,
        table_plane_camera=table_plane_in_camera(camera_to_world),
        table_size_m=(config.table_size_m[0], config.table_size_m[1]),
        objects=objects,
        rgb=rgb,
        depth=depth,
        depth_exact=view.depth,
        normals=view.normals,
        instance=view.instance,
        timings_s=timings,
        camera_view=view_kind,
        appearance=config.appearance,
        table_to_world=table_to_world,
    )


def _sensor_noise(view: Any, intrinsics: CameraIntrinsics, seed: int, config: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 5 of the module docstring: the noisy depth and, with ``rgb_noise_sigma``, noisy colour."""
    noise_rng = np.random.default_rng([seed, 4])
    depth = apply_depth_noise(view.depth, view.normals, intrinsics, noise_rng, config.noise)
    rgb = view.rgb
    if config.rgb_noise_sigma > 0:
        noisy = rgb.astype(np.float64) + noise_rng.normal(0.0, config.rgb_noise_sigma, size=rgb.shape)
        rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return depth, rgb


def _printed_textures(placements: list, colours: list[str], seed: int) -> list:
    """Each object's print; its own generator per object, so the flat colours and the table do not move."""
    return [
        printed_texture(object_body(name).mesh.bounds, transform, PALETTE[colour], np.random.default_rng([seed, 6, index]))
        for index, ((name, transform, _), colour) in enumerate(zip(placements, colours, strict=True))
    ]


def _best_layout(seed: int, n_objects: int, config: SceneConfig, intrinsics: CameraIntrinsics, timings: dict[str, float]):
    """Steps 1-3 of the module docstring, retried: the first layout whose camera sees every object
    enough, else the one whose least visible object is seen most. Adds to ``timings``."""
    timings["placement"] = timings["camera"] = 0.0
    best_layout = None
    for attempt in range(max(1, config.layout_attempts)):
        started = time.perf_counter()
        layout = place_objects(seed, n_objects, config, attempt)
        timings["placement"] += time.perf_counter() - started
        started = time.perf_counter()
        least_visible, layout_raycaster, layout_camera, layout_table = choose_camera(
            layout, intrinsics, config, seed, attempt
        )
        timings["camera"] += time.perf_counter() - started
        if best_layout is None or least_visible > best_layout[0]:
            best_layout = (least_visible, layout, layout_raycaster, layout_camera, layout_table)
        if least_visible >= config.min_visible_fraction:
            break
    assert best_layout is not None
    return best_layout[1:]


def _scene_objects(placements: list, colours: list[str], view: Any, world_to_camera: np.ndarray) -> tuple[SceneObject, ...]:
    """The objects' ground truth: names, colours, poses and the rendered masks."""
    return tuple(
        SceneObject(
            name=name,
            obj_id=ycb_obj_id(name),
            category=ycb_category(name),
            colour_name=colour,
            colour_rgb=PALETTE[colour],
            object_to_world=transform,
            pose=Pose.from_matrix(world_to_camera @ transform),
            supported_by=supported_by,
            visible_mask=view.visible_masks[index],
            amodal_mask=view.amodal_masks[index],
            visible_fraction=float(view.visible_fractions[index]),
        )
        for index, ((name, transform, supported_by), colour) in enumerate(zip(placements, colours, strict=True))
    )


# --------------------------------------------------------------------------------------------
# Writing a benchmark set


def write_scene_bop(scene: GeneratedScene, root: str, split: str = "test", scene_index: int | None = None) -> None:
    """Store ``scene`` as image 0 of BOP scene ``scene_index`` (default: the seed) under ``root``.

    Writes the frame with :func:`~scenecomplete.datasets.bop.write_bop_frame` (noisy depth,
    poses, amodal and visible masks) and :data:`BENCHMARK_SIDECAR` next to it. The models are
    written separately (:func:`write_benchmark_set` does both).
    """
    from scenecomplete.datasets.bop import BopObjectRecord, write_bop_frame
    from scenecomplete.datasets.io import join_url, write_bytes_atomic

    index = scene.seed if scene_index is None else int(scene_index)
    records = [
        BopObjectRecord(obj_id=obj.obj_id, pose=obj.pose, visible_mask=obj.visible_mask, amodal_mask=obj.amodal_mask)
        for obj in scene.objects
    ]
    write_bop_frame(
        root, split, index, 0, scene.rgb, scene.depth, scene.intrinsics, records, table_plane=scene.table_plane_camera
    )
    sidecar = {**scene.summary(), "bop_scene_id": f"{split}-{index:06d}-{0:06d}"}
    write_bytes_atomic(join_url(root, split, f"{index:06d}", BENCHMARK_SIDECAR), json.dumps(sidecar, indent=1).encode())


def write_benchmark_set(
    root: str,
    seeds: Iterable[int] = DEFAULT_SEEDS,
    split: str = "test",
    resolution: tuple[int, int] = (640, 480),
    config: SceneConfig | None = None,
    n_objects: int | None = None,
) -> list[dict[str, Any]]:
    """Generate one scene per seed and store them all as one BOP dataset under ``root``.

    Scene ``k`` of ``seeds`` becomes BOP scene folder ``k`` (image 0); the models of every object
    used are written once, in millimetres, with their YCB names.

    Returns:
        Each scene's :meth:`GeneratedScene.summary` plus its ``bop_scene_id`` and ``timings_s``.
    """
    from scenecomplete.datasets.bop import write_bop_models

    summaries = []
    used: dict[int, str] = {}
    for index, seed in enumerate(seeds):
        scene = generate_scene(int(seed), n_objects=n_objects, resolution=resolution, config=config)
        write_scene_bop(scene, root, split=split, scene_index=index)
        for obj in scene.objects:
            used[obj.obj_id] = obj.name
        summaries.append(
            {**scene.summary(), "bop_scene_id": f"{split}-{index:06d}-{0:06d}", "timings_s": dict(scene.timings_s)}
        )
    write_bop_models(root, {obj_id: load_ycb_model(name) for obj_id, name in used.items()}, names=dict(used))
    return summaries


__all__ = [
    "APPEARANCES",
    "BENCHMARK_SIDECAR",
    "CAMERAS",
    "DEFAULT_SEEDS",
    "TABLE_ID",
    "VIEWS",
    "GeneratedScene",
    "SceneConfig",
    "SceneObject",
    "camera_on_sphere",
    "d435_colour_intrinsics",
    "generate_scene",
    "place_objects",
    "table_plane_in_camera",
    "write_benchmark_set",
    "write_scene_bop",
]
