"""The simulation export: files that MuJoCo loads and a URDF parser reads, masses from the mesh,
and a settle check that tells a resting scene from a falling or tipping one."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from scenecomplete.errors import InputError
from scenecomplete.simulation import MujocoExportConfig, SimObject, export_scene
from scenecomplete.simulation.bodies import world_from_camera
from scenecomplete.simulation.decompose import collision_parts

mujoco = pytest.importorskip("mujoco")

# A camera 60 cm above the table looking straight down: the table's normal is the camera's -z.
PLANE = np.array([0.0, 0.0, -1.0, 0.6])
CONFIG = MujocoExportConfig()


def on_table(mesh: trimesh.Trimesh, height: float, x: float = 0.0, tilt_deg: float = 0.0) -> np.ndarray:
    """Object-to-camera pose putting ``mesh``'s origin ``height`` above the table at ``x``, its
    z axis up, tilted about its x axis by ``tilt_deg``."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix()
    pose[:3, 3] = [x, 0.0, 0.6 - height]
    return pose


BOX = trimesh.creation.box((0.06, 0.04, 0.10))
CAN = trimesh.creation.cylinder(radius=0.033, height=0.12, sections=32)


def stable_scene() -> list[SimObject]:
    return [SimObject(0, "red box", BOX, on_table(BOX, 0.05)), SimObject(1, "soup can", CAN, on_table(CAN, 0.06, x=0.12))]


def test_a_resting_scene_settles_and_its_files_load(tmp_path):
    export = export_scene(stable_scene(), PLANE, CONFIG)
    assert export.report.settled
    assert all(o.displacement_m < 0.002 and o.rotation_deg < 1.0 for o in export.report.objects)
    assert export.report.max_penetration_m < 1e-3
    scene = export.write(tmp_path)
    model = mujoco.MjModel.from_xml_path(str(scene))  # the files as written, from their folder
    assert model.nbody == 3 and model.njnt == 2  # world + two free bodies
    names = {model.body(i).name for i in range(model.nbody)}
    assert {"obj_000", "obj_001"} <= names


def test_a_floating_and_a_tipping_object_do_not_settle():
    floating = SimObject(0, "box", BOX, on_table(BOX, 0.10))  # 5 cm above the table: it falls
    tipping = SimObject(1, "box", BOX, on_table(BOX, 0.05, x=0.2, tilt_deg=35.0))  # on an edge: it tips
    export = export_scene([floating, tipping], PLANE, CONFIG)
    falls, tips = export.report.objects
    assert not export.report.settled
    assert falls.displacement_m == pytest.approx(0.05, abs=0.005) and not falls.settled
    assert tips.rotation_deg > 20.0 and not tips.settled


def test_interpenetrating_objects_report_their_depth_and_are_pushed_apart():
    first = SimObject(0, "box", BOX, on_table(BOX, 0.05))
    second = SimObject(1, "box", BOX, on_table(BOX, 0.05, x=0.04))  # 2 cm into the first
    export = export_scene([first, second], PLANE, CONFIG)
    assert export.report.max_penetration_m == pytest.approx(0.02, abs=0.005)
    assert not export.report.settled


def test_urdfs_parse_with_a_standard_parser(tmp_path):
    yourdfpy = pytest.importorskip("yourdfpy")
    export = export_scene(stable_scene(), PLANE, CONFIG)
    export.write(tmp_path)
    for name in ("obj_000", "obj_001", "table"):
        robot = yourdfpy.URDF.load(str(tmp_path / "urdf" / f"{name}.urdf"), build_collision_scene_graph=True, load_collision_meshes=True)
        assert robot.validate(), name
        link = robot.robot.links[0]
        if name != "table":
            assert link.inertial.mass > 0
            assert robot.collision_scene is not None and len(robot.collision_scene.geometry) == len(link.collisions)


def test_mass_is_volume_times_the_prompts_density_and_inertia_is_the_meshes():
    export = export_scene(stable_scene(), PLANE, CONFIG.model_copy(update={"densities": {"can": 1200.0}}))
    box, can = export.report.objects
    assert box.density == 300.0 and box.mass_kg == pytest.approx(300.0 * 0.06 * 0.04 * 0.10)
    assert can.density == 1200.0 and can.mass_kg == pytest.approx(1200.0 * float(CAN.volume))
    scene = json.loads(export.files["scene.json"])
    assert scene["objects"][1]["mass_kg"] == pytest.approx(can.mass_kg)
    urdf = export.files["urdf/obj_000.urdf"].decode()
    expected = 300.0 * 0.06 * 0.04 * 0.10 * (0.04**2 + 0.10**2) / 12  # a box's ixx
    assert f'ixx="{expected:.9g}"' in urdf


def test_the_density_comes_from_the_last_known_word_of_the_prompt():
    assert CONFIG.density_of("red mug")[1] == "mug"
    assert CONFIG.density_of("025_mug")[1] == "mug"
    assert CONFIG.density_of("blue thing") == (CONFIG.default_density, "")
    assert MujocoExportConfig(densities={"thing": 42.0}).density_of("blue thing") == (42.0, "thing")


def test_the_world_is_the_tables_frame():
    world, source = world_from_camera(PLANE, stable_scene())
    assert source == "segmentation"
    assert np.allclose(world[:3, :3] @ np.array([0.0, 0.0, -1.0]), [0.0, 0.0, 1.0])  # the table's normal is up
    on_plane = np.array([0.3, 0.1, 0.6, 1.0])
    assert world[2] @ on_plane == pytest.approx(0.0)
    _, assumed = world_from_camera(None, stable_scene())
    assert assumed == "assumed"
    with pytest.raises(InputError, match="table_plane"):
        world_from_camera(np.array([0.0, 0.0, 0.0, 1.0]), stable_scene())


def test_collision_parts_are_bounded_and_convex():
    # An L-shaped block: concave, so CoACD cuts it; a single hull would fill the notch.
    shape = trimesh.boolean.union([trimesh.creation.box((0.1, 0.02, 0.02)), trimesh.creation.box((0.02, 0.02, 0.1))])
    parts = collision_parts(shape, CONFIG.model_copy(update={"max_hulls": 3}))
    assert 2 <= len(parts) <= 3
    assert all(part.is_convex for part in parts)
    assert sum(part.volume for part in parts) < 0.8 * shape.convex_hull.volume
    assert len(collision_parts(shape, CONFIG.model_copy(update={"decomposition": "convex_hull"}))) == 1


def test_decompositions_on_two_threads_at_once_do_not_abort_the_process():
    # CoACD aborts the whole process when two calls overlap; a dataset runs scenes on threads.
    import subprocess
    import sys
    from pathlib import Path

    script = (
        "from concurrent.futures import ThreadPoolExecutor\n"
        "import trimesh\n"
        "from scenecomplete.simulation import MujocoExportConfig\n"
        "from scenecomplete.simulation.decompose import collision_parts\n"
        "shape = trimesh.boolean.union([trimesh.creation.box((0.1, 0.02, 0.02)), trimesh.creation.box((0.02, 0.02, 0.1))])\n"
        "with ThreadPoolExecutor(2) as pool:\n"
        "    print(list(pool.map(lambda _: len(collision_parts(shape, MujocoExportConfig())), range(4))))\n"
    )
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
