"""Physical refinement: the exported scene's poses moved to where the objects physically rest.

Two damped phases in MuJoCo, from the exported poses:

1. *separate*: gravity off, every velocity set to zero after each step: the contacts push
   interpenetrating objects (and objects sunk into the table) apart along their contact normals
   a little at a time, so nothing is thrown; objects that do not touch stay where they are.
2. *rest*: gravity on, every free body damped: a floating object comes down onto what is under
   it, an object whose completed underside does not carry it tips onto one that does.

With ``refine_turns`` off, every body keeps the orientation it was exported with and only
translates: overlaps and the gap to the table close, and a completion with a wrong underside is
not turned onto another face.

The damping is a time constant (``refine_damping_s``): each body's velocity decays as
``exp(-t / tau)``, whatever its mass. The result is an alternative to the reconstruction's poses,
never a replacement: the settle check of the export as it is stays the plausibility figure.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from scenecomplete.simulation.settle import body_pose, mujoco_module, steps

if TYPE_CHECKING:
    from scenecomplete.simulation.params import ExportParams


def refine_poses(model, names: list[str], config: "ExportParams") -> dict[str, np.ndarray]:
    """Per body name, its object-to-world pose ``(4, 4)`` after the two phases (``model`` is
    changed: gravity and damping). A body whose simulation did not stay finite keeps its start."""
    mujoco = mujoco_module()
    data = mujoco.MjData(model)
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in names}
    mujoco.mj_forward(model, data)
    start = {name: body_pose(data, i) for name, i in ids.items()}
    keep = _turns(model, data, ids.values()) if not config.refine_turns else None
    gravity = model.opt.gravity.copy()
    model.opt.gravity[:] = 0.0
    for _ in range(steps(config.refine_separate_s, model)):
        mujoco.mj_step(model, data)
        # From rest at every step, a contact moves its bodies by a share of its depth: the
        # overlap shrinks geometrically and nothing gathers the speed to be thrown.
        data.qvel[:] = 0.0
        _hold(data, keep)
    model.opt.gravity[:] = gravity
    _damp(model, ids.values(), config.refine_damping_s)
    for _ in range(steps(config.refine_rest_s, model)):
        mujoco.mj_step(model, data)
        _hold(data, keep)
    mujoco.mj_forward(model, data)
    found = {}
    for name, i in ids.items():
        pose = body_pose(data, i)
        found[name] = pose if np.isfinite(pose).all() else start[name]
    return found


def _turns(model, data, bodies) -> list[tuple[int, int, np.ndarray]]:
    """Each free body's quaternion address in qpos, angular dof address and starting quaternion."""
    held = []
    for body in bodies:
        joint = int(model.body_jntadr[body])
        if joint >= 0:
            address = int(model.jnt_qposadr[joint])
            held.append((address + 3, int(model.jnt_dofadr[joint]) + 3, data.qpos[address + 3 : address + 7].copy()))
    return held


def _hold(data, keep: list[tuple[int, int, np.ndarray]] | None) -> None:
    """Orientations back to their start and no spin: the bodies only translate."""
    for quaternion, spin, start in keep or ():
        data.qpos[quaternion : quaternion + 4] = start
        data.qvel[spin : spin + 3] = 0.0


def _damp(model, bodies, tau: float) -> None:
    """Damping of each body's free joint for a velocity time constant ``tau`` seconds: mass / tau on
    the translations, the mean principal inertia / tau on the rotations."""
    for body in bodies:
        joint = int(model.body_jntadr[body])
        if joint < 0:
            continue
        dof = int(model.jnt_dofadr[joint])
        model.dof_damping[dof : dof + 3] = float(model.body_mass[body]) / tau
        model.dof_damping[dof + 3 : dof + 6] = float(np.mean(model.body_inertia[body])) / tau
