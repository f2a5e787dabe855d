"""Simulator state and robot geometry: record a moment of one env, redraw it in another.

The app records the simulator state of one env after every step of a segment
(:meth:`SimulatorProbe.capture`, cheap: a few native calls), sends the rows to a render
process, which restores them one by one into its own copy of the env
(:meth:`SimulatorProbe.restore`) and calls ``env.render()``; or it hands the robot's shapes
(:meth:`SimulatorProbe.shapes`) and per-body world poses (:meth:`SimulatorProbe.body_poses`)
to a 3D viewer, which draws the robot from primitives, no meshes needed.

Two simulators are covered:

* pybullet-envs-gymnasium's MJCF envs (``AntBulletEnv-v0``, ``HopperBulletEnv-v0``, ...). The
  state is each robot body's base pose and velocity, every joint's position and velocity, and
  the point the render camera looks at (``robot.body_real_xyz``); restoring also reruns
  ``robot.calc_state()`` so the robot's derived fields follow. The visual shapes come from
  ``getVisualShapeData``; for MJCF ``fromto`` capsules pybullet reports no orientation (it
  bakes the axis into the render mesh), so the axis is read from the robot's MJCF file.
* gymnasium's MuJoCo envs (``Ant-v5``, ``Hopper-v5``, ...): the state is ``qpos`` then
  ``qvel``; the shapes are the model's geoms.

Conventions: metres, radians; quaternions are always (w, x, y, z) (pybullet's are (x, y, z, w)
and are converted at the boundary). This package draws nothing and imports no app code.
"""

from __future__ import annotations

import gymnasium as gym

from ppg_core.sim.bullet import BulletLayout, BulletProbe, _bullet_supported
from ppg_core.sim.mujoco import MujocoProbe, _mujoco_supported
from ppg_core.sim.probe import POSE_SIZE, Shape, ShapeKind, SimulatorProbe, pose_shapes, robot_bounds
from ppg_core.sim.quaternions import (
    compose_poses,
    quaternion_conjugate,
    quaternion_from_z_axis,
    quaternion_multiply,
    quaternion_rotate,
    quaternion_to_matrix,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)

__all__ = [
    "POSE_SIZE",
    "BulletLayout",
    "BulletProbe",
    "MujocoProbe",
    "Shape",
    "ShapeKind",
    "SimulatorProbe",
    "compose_poses",
    "pose_shapes",
    "probe_for",
    "quaternion_conjugate",
    "quaternion_from_z_axis",
    "quaternion_multiply",
    "quaternion_rotate",
    "quaternion_to_matrix",
    "robot_bounds",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]


def probe_for(env: gym.Env) -> SimulatorProbe | None:
    """The probe of ``env``'s simulator, or None for an env this module cannot redraw.

    Only modules already imported are consulted (an env of a simulator that was never
    imported cannot be one of its envs), so asking never loads pybullet or MuJoCo."""
    if _mujoco_supported(env):
        return MujocoProbe(env)
    if _bullet_supported(env):
        return BulletProbe(env)
    return None
