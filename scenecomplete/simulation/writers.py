"""The exported files: an MJCF scene, one URDF per object and one for the table, OBJ meshes.

Layout, relative to the export folder (MJCF and URDF name their meshes by relative path, so the
folder can be moved as a whole)::

    scene.xml                     MuJoCo: table box, every object a free body (visual + collision)
    urdf/obj_<i>.urdf             one link: visual mesh, collision parts, inertial (object frame)
    urdf/table.urdf               the table box (load it with a fixed base)
    meshes/obj_<i>_visual.obj     the reconstruction, object frame, metres
    meshes/obj_<i>_collision_<k>.obj   its convex parts
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence
from xml.etree import ElementTree as ET

import numpy as np

from scenecomplete.simulation.bodies import Body, Table

if TYPE_CHECKING:
    import trimesh

    from scenecomplete.simulation.params import ExportParams

# One colour per object, as scene.glb and the preview use (tab10).
_PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
) / 255.0  # fmt: skip


def _f(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def body_name(body: Body) -> str:
    return f"obj_{body.source.index:03d}"


def mesh_files(body: Body) -> dict[str, "trimesh.Trimesh"]:
    """The body's meshes by their path in the export: the visual one, then each collision part."""
    name = body_name(body)
    files = {f"meshes/{name}_visual.obj": body.source.mesh}
    files.update({f"meshes/{name}_collision_{k:02d}.obj": part for k, part in enumerate(body.parts)})
    return files


def obj_bytes(mesh: "trimesh.Trimesh") -> bytes:
    """A mesh as Wavefront OBJ (positions and faces only: every simulator reads it)."""
    from trimesh.exchange.obj import export_obj

    return export_obj(mesh, include_normals=False, include_color=False, include_texture=False, digits=7).encode()


def quaternion_wxyz(rotation: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return np.array([w, x, y, z])


def mjcf(bodies: Sequence[Body], table: Table, config: "ExportParams") -> bytes:
    """The MuJoCo scene: gravity -z, the static table, each object a free body with its visual
    mesh (no contacts) and its convex parts (contacts), mass and inertia given explicitly."""
    root = ET.Element("mujoco", model="scenecomplete")
    # balanceinertia: a thin object's inertia can miss the triangle inequality by rounding only.
    ET.SubElement(root, "compiler", angle="radian", meshdir="meshes", balanceinertia="true", boundmass="1e-5", boundinertia="1e-12")
    # Elliptic cones with impratio > 1 keep resting objects from creeping under MuJoCo's soft contacts.
    ET.SubElement(
        root, "option", timestep=f"{config.timestep_s:g}", gravity="0 0 -9.81", integrator="implicitfast",
        cone="elliptic", impratio=f"{config.impratio:g}",
    )  # fmt: skip
    default = ET.SubElement(root, "default")
    ET.SubElement(
        default, "geom", friction=_f(config.friction), condim=str(config.condim), solref=f"{config.contact_timeconst_s:g} 1"
    )
    asset = ET.SubElement(root, "asset")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos="0 0 2", dir="0 0 -1", directional="true")
    ET.SubElement(
        world, "geom", name="table", type="box", size=_f(table.half_size), rgba="0.6 0.5 0.4 1",
        pos=_f([*table.centre, -table.half_size[2]]),
    )  # fmt: skip
    for body in bodies:
        name = body_name(body)
        rgba = _f([*_PALETTE[body.source.index % len(_PALETTE)], 1.0])
        element = ET.SubElement(
            world, "body", name=name, pos=_f(body.world_pose[:3, 3]), quat=_f(quaternion_wxyz(body.world_pose[:3, :3]))
        )
        ET.SubElement(element, "freejoint", name=f"{name}_free")
        ET.SubElement(element, "inertial", pos=_f(body.centre_of_mass), mass=f"{body.mass:.9g}", fullinertia=_f(_six(body.inertia)))
        for path in mesh_files(body):
            mesh_name = path.removeprefix("meshes/").removesuffix(".obj")
            visual = mesh_name.endswith("_visual")
            # The visual mesh may be open or thin: its own inertia is never used, so "shell" keeps
            # the compiler from refusing it; the convex parts are closed.
            ET.SubElement(asset, "mesh", name=mesh_name, file=path.removeprefix("meshes/"), inertia="shell" if visual else "convex")
            if visual:
                ET.SubElement(element, "geom", name=mesh_name, type="mesh", mesh=mesh_name, contype="0", conaffinity="0", group="1", mass="0", rgba=rgba)
            else:
                ET.SubElement(element, "geom", name=mesh_name, type="mesh", mesh=mesh_name, group="3", mass="0", rgba=rgba)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode").encode() + b"\n"


def _six(inertia: np.ndarray) -> list[float]:
    """MuJoCo's fullinertia order: ixx iyy izz ixy ixz iyz."""
    return [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]


def urdf(body: Body, config: "ExportParams") -> bytes:
    """One object's URDF: a single link in its object frame (its world pose is in scene.json)."""
    name = body_name(body)
    robot = ET.Element("robot", name=name)
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_f(body.centre_of_mass), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=f"{body.mass:.9g}")
    i = body.inertia
    ET.SubElement(
        inertial, "inertia", ixx=f"{i[0, 0]:.9g}", ixy=f"{i[0, 1]:.9g}", ixz=f"{i[0, 2]:.9g}",
        iyy=f"{i[1, 1]:.9g}", iyz=f"{i[1, 2]:.9g}", izz=f"{i[2, 2]:.9g}",
    )  # fmt: skip
    for path in mesh_files(body):
        kind = "visual" if path.endswith("_visual.obj") else "collision"
        element = ET.SubElement(link, kind)
        ET.SubElement(element, "origin", xyz="0 0 0", rpy="0 0 0")
        geometry = ET.SubElement(element, "geometry")
        ET.SubElement(geometry, "mesh", filename=f"../{path}", scale="1 1 1")
    _friction(link, config)
    ET.indent(robot)
    return b'<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode").encode() + b"\n"


def table_urdf(table: Table, config: "ExportParams") -> bytes:
    """The table box as a URDF link whose top face is z = 0 (load it with a fixed base)."""
    robot = ET.Element("robot", name="table")
    link = ET.SubElement(robot, "link", name="table")
    for kind in ("visual", "collision"):
        element = ET.SubElement(link, kind)
        ET.SubElement(element, "origin", xyz=_f([*table.centre, -table.half_size[2]]), rpy="0 0 0")
        ET.SubElement(ET.SubElement(element, "geometry"), "box", size=_f(2 * table.half_size))
    inertial = ET.SubElement(link, "inertial")  # a fixed base ignores it; parsers want one
    ET.SubElement(inertial, "mass", value="0")
    ET.SubElement(inertial, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")
    _friction(link, config)
    ET.indent(robot)
    return b'<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode").encode() + b"\n"


def _friction(link: ET.Element, config: "ExportParams") -> None:
    # Not in the URDF standard: PyBullet reads <contact>; other parsers ignore it.
    contact = ET.SubElement(link, "contact")
    ET.SubElement(contact, "lateral_friction", value=f"{config.friction[0]:g}")
    ET.SubElement(contact, "spinning_friction", value=f"{config.friction[1]:g}")
    ET.SubElement(contact, "rolling_friction", value=f"{config.friction[2]:g}")
