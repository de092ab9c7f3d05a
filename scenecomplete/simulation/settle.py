"""The settle check: load the exported MJCF in MuJoCo, simulate, measure how far each object moved.

A plausible reconstruction rests where it was placed: objects that interpenetrate are pushed
apart, one floating above the table falls, one completed with the wrong underside tips over.
The check records each object's displacement and rotation after ``settle_s`` seconds and the
deepest contact at t = 0; an object settles when it moved less than ``settled_m`` and
``settled_deg``, a scene when all of its objects do.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

import numpy as np

from scenecomplete.errors import BackendUnavailable, InputError

if TYPE_CHECKING:
    from scenecomplete.simulation.params import ExportParams

UNSTABLE_M = 1e3
"""What a displacement reads when the simulation blew up (a non-finite position)."""


def mujoco_module():
    try:
        import mujoco
    except ImportError as error:
        raise BackendUnavailable(
            "the simulate stage needs MuJoCo: pip install 'scenecomplete[simulation]' (the mujoco package, CPU)"
        ) from error
    return mujoco


def load_model(files: Mapping[str, bytes], folder: Path | None = None):
    """The MuJoCo model of an export's files (``scene.xml`` and the meshes it names), written to
    ``folder`` (a temporary one by default) and loaded from there as a user would."""
    mujoco = mujoco_module()
    with tempfile.TemporaryDirectory(prefix="scenecomplete-mjcf-") as temporary:
        root = Path(folder or temporary)
        for name, data in files.items():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes(data)
        try:
            return mujoco.MjModel.from_xml_path(str(root / "scene.xml"))
        except ValueError as error:
            raise InputError(root / "scene.xml", f"MuJoCo cannot load the exported scene: {error}") from error


def settle(model, names: list[str], config: "ExportParams") -> dict[str, dict[str, object]]:
    """Simulate ``model`` for ``config.settle_s`` seconds; per body name: ``displacement_m`` (of
    its centre of mass), ``origin_displacement_m`` (of its frame's origin), ``rotation_deg``,
    ``penetration_m`` (deepest contact at t = 0), ``settled`` and ``settled_pose`` ``(4, 4)``
    (object to world, after the simulation)."""
    mujoco = mujoco_module()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in names}
    # The centre of mass, not the frame's origin: a model's origin can lie far outside it (a YCB
    # can's is 7 cm from its centre), and a small turn would then read as a large move.
    start = {name: (data.xipos[i].copy(), data.xquat[i].copy(), data.xpos[i].copy()) for name, i in ids.items()}
    depth = _penetrations(model, data)
    for _ in range(steps(config.settle_s, model)):
        mujoco.mj_step(model, data)
    found = {}
    for name, i in ids.items():
        position, quaternion = data.xpos[i], data.xquat[i]
        if np.isfinite(position).all() and np.isfinite(quaternion).all():
            moved = float(np.linalg.norm(data.xipos[i] - start[name][0]))
            origin_moved = float(np.linalg.norm(position - start[name][2]))
            turned = _quaternion_angle(quaternion, start[name][1])
            pose = body_pose(data, i)
        else:
            moved, origin_moved, turned, pose = UNSTABLE_M, UNSTABLE_M, 180.0, np.eye(4)
        found[name] = {
            "displacement_m": moved,
            "origin_displacement_m": origin_moved,
            "rotation_deg": turned,
            "penetration_m": depth.get(i, 0.0),
            "settled": moved < config.settled_m and turned < config.settled_deg,
            "settled_pose": pose,
        }
    return found


def steps(seconds: float, model) -> int:
    """Simulation steps in ``seconds`` at the model's time step."""
    return int(round(seconds / model.opt.timestep))


def body_pose(data, body: int) -> np.ndarray:
    """The ``(4, 4)`` object-to-world pose of body id ``body`` in MuJoCo ``data``."""
    pose = np.eye(4)
    pose[:3, :3] = data.xmat[body].reshape(3, 3)
    pose[:3, 3] = data.xpos[body]
    return pose


def _quaternion_angle(first: np.ndarray, second: np.ndarray) -> float:
    """Degrees between two unit quaternions (w, x, y, z)."""
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(first, second)))))))


def rotation_between(first: np.ndarray, second: np.ndarray) -> float:
    """Degrees of the rotation taking the ``(3, 3)`` rotation ``first`` to ``second``."""
    cosine = (float(np.trace(first.T @ second)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _penetrations(model, data) -> dict[int, float]:
    """Per body id, the deepest penetrating contact it is part of (metres, positive)."""
    deepest: dict[int, float] = {}
    for contact in data.contact[: data.ncon]:
        if contact.dist >= 0:
            continue
        for geom in (contact.geom1, contact.geom2):
            body = int(model.geom_bodyid[geom])
            deepest[body] = max(deepest.get(body, 0.0), float(-contact.dist))
    return deepest


def cpu_seconds() -> float:
    """CPU seconds of this process so far (every thread: CoACD and MuJoCo may use several)."""
    return time.process_time()
