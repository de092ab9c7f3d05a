"""A scene's object set to simulator files and a settle report.

``export_scene`` takes any set of placed objects (the chosen top-1 scene, one sample of the
multi-hypothesis scenes, or the ground truth) and a table plane, all in the camera frame, and
returns the files (see :mod:`.writers` for the layout) with the settle check's report.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from scenecomplete.simulation.bodies import Body, SimObject, mass_properties, table_under, world_from_camera
from scenecomplete.simulation.decompose import collision_parts
from scenecomplete.simulation.refine import refine_poses
from scenecomplete.simulation.report import ObjectSettle, RefinedObject, RefinedReport, SettleReport
from scenecomplete.simulation.settle import cpu_seconds, load_model, mujoco_module, rotation_between, settle
from scenecomplete.simulation.writers import body_name, mesh_files, mjcf, obj_bytes, table_urdf, urdf

if TYPE_CHECKING:
    from scenecomplete.simulation.params import ExportParams


@dataclass(frozen=True)
class SimulationExport:
    """The exported files by relative path (``scene.xml``, ``scene.json``, ``urdf/…``, ``meshes/…``)
    and the settle check of the scene they describe."""

    files: dict[str, bytes]
    report: SettleReport

    def write(self, folder: str | Path) -> Path:
        """Write every file under ``folder`` (created); returns the path of ``scene.xml``."""
        root = Path(folder)
        for name, data in self.files.items():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes(data)
        return root / "scene.xml"


class Exporter:
    """The simulate stage's backend: :func:`export_scene` under one config."""

    def __init__(self, config: "ExportParams") -> None:
        mujoco_module()  # fail at build, with what to install, not half-way through a scene
        self.config = config

    def export(self, objects: Sequence[SimObject], table_plane: np.ndarray | None) -> SimulationExport:
        return export_scene(objects, table_plane, self.config)


def export_scene(
    objects: Sequence[SimObject], table_plane: np.ndarray | None, config: "ExportParams"
) -> SimulationExport:
    """MJCF, URDFs and meshes of ``objects`` on the table ``table_plane`` (camera frame), settled."""
    started = cpu_seconds()
    world, source = world_from_camera(table_plane, objects)
    bodies = [_body(obj, world, config) for obj in objects]
    table = table_under(bodies, config, source)
    files: dict[str, bytes] = {"scene.xml": mjcf(bodies, table, config), "urdf/table.urdf": table_urdf(table, config)}
    for body in bodies:
        files[f"urdf/{body_name(body)}.urdf"] = urdf(body, config)
        files.update({path: obj_bytes(mesh) for path, mesh in mesh_files(body).items()})
    exported = cpu_seconds()
    names = [body_name(body) for body in bodies]
    model = load_model(files)
    outcome = settle(model, names, config)
    settled = cpu_seconds()
    refined = _refined(model, bodies, table, files, world, config) if config.refine and bodies else None
    rows = tuple(_row(body, outcome[body_name(body)]) for body in bodies)
    report = SettleReport(
        settled=all(row.settled for row in rows),
        objects=rows,
        simulated_s=config.settle_s,
        settled_m=config.settled_m,
        settled_deg=config.settled_deg,
        max_penetration_m=max((row.penetration_m for row in rows), default=0.0),
        table=source,
        export_cpu_s=exported - started,
        settle_cpu_s=settled - exported,
        refined=refined,
    )
    files["scene.json"] = _scene_json(bodies, table, world)
    files["settle.json"] = report.model_dump_json(indent=1).encode()
    return SimulationExport(files=files, report=report)


def _refined(model, bodies: Sequence[Body], table, files: dict[str, bytes], world: np.ndarray, config: "ExportParams") -> RefinedReport:
    """The physical refinement (:mod:`.refine`) of the exported scene, written beside it as
    ``refined.xml`` (the same bodies and meshes at the refined poses) and ``refined.json``; the
    refined scene is then settle-checked as the export was, from rest."""
    started = cpu_seconds()
    names = [body_name(body) for body in bodies]
    poses = refine_poses(model, names, config)
    moved = [replace(body, world_pose=poses[body_name(body)]) for body in bodies]
    files["refined.xml"] = mjcf(moved, table, config)
    check = settle(load_model({**files, "scene.xml": files["refined.xml"]}), names, config)
    camera_from_world = np.linalg.inv(world)
    rows = []
    for before, after in zip(bodies, moved, strict=True):
        found: dict[str, Any] = check[body_name(after)]
        rows.append(
            RefinedObject(
                index=after.source.index,
                pose_camera=_rows(camera_from_world @ after.world_pose),
                shift_m=float(np.linalg.norm(after.world_pose[:3, 3] - before.world_pose[:3, 3])),
                turn_deg=rotation_between(before.world_pose[:3, :3], after.world_pose[:3, :3]),
                penetration_m=float(found["penetration_m"]),
                displacement_m=float(found["displacement_m"]),
                rotation_deg=float(found["rotation_deg"]),
                settled=bool(found["settled"]),
            )
        )
    report = RefinedReport(
        objects=tuple(rows),
        settled=all(row.settled for row in rows),
        max_penetration_m=max(row.penetration_m for row in rows),
        cpu_s=cpu_seconds() - started,
    )
    files["refined.json"] = report.model_dump_json(indent=1).encode()
    return report


def _rows(matrix: np.ndarray) -> tuple[tuple[float, float, float, float], ...]:
    return tuple((float(a), float(b), float(c), float(d)) for a, b, c, d in np.asarray(matrix))


def _body(obj: SimObject, world: np.ndarray, config: "ExportParams") -> Body:
    density, _ = config.density_of(obj.name)
    mass, volume, source, centre, inertia = mass_properties(obj.mesh, density)
    return Body(
        source=obj,
        parts=collision_parts(obj.mesh, config),
        mass=mass,
        density=density,
        volume=volume,
        mass_from=source,
        centre_of_mass=centre,
        inertia=inertia,
        world_pose=world @ np.asarray(obj.pose, dtype=np.float64),
    )


def _row(body: Body, outcome: dict[str, Any]) -> ObjectSettle:
    return ObjectSettle(
        index=body.source.index,
        name=body.source.name,
        mass_kg=body.mass,
        density=body.density,
        volume_m3=body.volume,
        mass_from=body.mass_from,
        hulls=len(body.parts),
        displacement_m=float(outcome["displacement_m"]),
        rotation_deg=float(outcome["rotation_deg"]),
        penetration_m=float(outcome["penetration_m"]),
        settled=bool(outcome["settled"]),
        settled_pose=_rows(outcome["settled_pose"]),
    )


def _scene_json(bodies: Sequence[Body], table, world: np.ndarray) -> bytes:
    """What a URDF-based simulator needs to place the URDFs: each object's world pose, the table."""
    document = {
        "frame": "world: z up along the table's normal, table top at z = 0, metres; pose = object-to-world",
        "world_from_camera": world.tolist(),
        "table": {"urdf": "urdf/table.urdf", "centre": [*map(float, table.centre), 0.0],
                  "size": (2 * table.half_size).tolist(), "source": table.source},
        "objects": [
            {
                "index": body.source.index,
                "name": body.source.name,
                "urdf": f"urdf/{body_name(body)}.urdf",
                "pose": body.world_pose.tolist(),
                "position": body.world_pose[:3, 3].tolist(),
                "quaternion_xyzw": _xyzw(body.world_pose[:3, :3]),
                "mass_kg": body.mass,
                "density": body.density,
                "collision_parts": len(body.parts),
            }
            for body in bodies
        ],
    }
    return json.dumps(document, indent=1).encode()


def _xyzw(rotation: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_quat().tolist()
