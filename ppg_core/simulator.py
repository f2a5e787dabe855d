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
and are converted at the boundary). This module draws nothing and imports no app code.
"""

from __future__ import annotations

import math
import os
import sys
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np

ShapeKind = Literal["box", "sphere", "capsule", "cylinder", "ellipsoid", "mesh"]

POSE_SIZE = 7
"""A pose row: world position x, y, z (m) then the orientation quaternion w, x, y, z."""


@dataclass(frozen=True)
class Shape:
    """One visual shape of the robot, fixed to one of its bodies.

    ``size`` by kind: box: half extents (x, y, z); sphere: (radius,); capsule and cylinder:
    (radius, half_length) along the shape's local z axis (a capsule's half length excludes its
    caps); ellipsoid: the three radii; mesh: (). The probes here report a mesh as the box of
    its bounding box when the simulator gives one, and leave it out otherwise.
    """

    body: int
    """Row of :meth:`SimulatorProbe.body_poses` this shape moves with."""
    kind: ShapeKind
    size: tuple[float, ...]
    position: tuple[float, float, float]
    """In the body's frame (m)."""
    quaternion: tuple[float, float, float, float]
    """In the body's frame (w, x, y, z)."""
    rgba: tuple[float, float, float, float]
    """Colour, each channel in 0..1."""
    name: str


class SimulatorProbe(Protocol):
    """Reads and writes the simulator state of one env, and describes its robot."""

    @property
    def state_size(self) -> int:
        """Length of the vectors :meth:`capture` returns and :meth:`restore` takes."""
        ...

    def capture(self) -> np.ndarray:
        """float64 ``[state_size]``: everything needed to redraw the env's current moment."""
        ...

    def restore(self, state: np.ndarray) -> None:
        """Put the env in ``state`` (from :meth:`capture` of an env with the same id), so
        that ``env.render()`` and :meth:`body_poses` show that moment."""
        ...

    def shapes(self) -> list[Shape]:
        """The robot's visual shapes (no floor, plane or stadium)."""
        ...

    def body_poses(self) -> np.ndarray:
        """float64 ``[bodies, 7]``: world pose of every body row used by :meth:`shapes`, now."""
        ...


# ---------------------------------------------------------------------------------------------
# Pure math: quaternions (w, x, y, z) and poses.


def quaternion_multiply(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Hamilton product ``left ⊗ right`` of (..., 4) arrays: rotate by ``right``, then ``left``."""
    lw, lx, ly, lz = np.moveaxis(np.asarray(left, dtype=np.float64), -1, 0)
    rw, rx, ry, rz = np.moveaxis(np.asarray(right, dtype=np.float64), -1, 0)
    return np.stack(
        (
            lw * rw - lx * rx - ly * ry - lz * rz,
            lw * rx + lx * rw + ly * rz - lz * ry,
            lw * ry - lx * rz + ly * rw + lz * rx,
            lw * rz + lx * ry - ly * rx + lz * rw,
        ),
        axis=-1,
    )


def quaternion_rotate(quaternion: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by unit (..., 4) quaternions (v' = v + 2w(u×v) + 2u×(u×v))."""
    quaternion = np.asarray(quaternion, dtype=np.float64)
    vector = np.asarray(vector, dtype=np.float64)
    scalar = quaternion[..., :1]
    axis = quaternion[..., 1:]
    twice_cross = 2.0 * np.cross(axis, vector)
    return vector + scalar * twice_cross + np.cross(axis, twice_cross)


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of unit (..., 4) quaternions."""
    w, x, y, z = np.moveaxis(np.asarray(quaternion, dtype=np.float64), -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def quaternion_conjugate(quaternion: np.ndarray) -> np.ndarray:
    """The inverse of unit (..., 4) quaternions."""
    return np.asarray(quaternion, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_from_z_axis(direction: Sequence[float]) -> tuple[float, float, float, float]:
    """The shortest rotation taking the local z axis onto ``direction`` (any length > 0).

    MJCF ``fromto`` capsules and cylinders are given by their end points; the shapes here
    are along local z, so this is their orientation."""
    unit = np.asarray(direction, dtype=np.float64)
    unit = unit / np.linalg.norm(unit)
    cosine = float(unit[2])
    axis = np.array([-unit[1], unit[0], 0.0])  # cross(z, unit)
    sine = float(np.linalg.norm(axis))
    if sine < 1e-12:
        return (1.0, 0.0, 0.0, 0.0) if cosine > 0 else (0.0, 1.0, 0.0, 0.0)
    half_angle = 0.5 * math.atan2(sine, cosine)
    x, y, z = axis / sine * math.sin(half_angle)
    return (math.cos(half_angle), float(x), float(y), float(z))


def xyzw_to_wxyz(quaternion: Sequence[float]) -> tuple[float, float, float, float]:
    """pybullet's (x, y, z, w) order to this module's (w, x, y, z)."""
    x, y, z, w = quaternion
    return (float(w), float(x), float(y), float(z))


def wxyz_to_xyzw(quaternion: Sequence[float]) -> tuple[float, float, float, float]:
    """This module's (w, x, y, z) order to pybullet's (x, y, z, w)."""
    w, x, y, z = quaternion
    return (float(x), float(y), float(z), float(w))


def compose_poses(parent: np.ndarray, child: np.ndarray) -> np.ndarray:
    """(..., 7) world poses of frames given by ``child`` poses inside ``parent`` frames."""
    parent = np.asarray(parent, dtype=np.float64)
    child = np.asarray(child, dtype=np.float64)
    position = parent[..., :3] + quaternion_rotate(parent[..., 3:], child[..., :3])
    return np.concatenate((position, quaternion_multiply(parent[..., 3:], child[..., 3:])), axis=-1)


def pose_shapes(shapes: Sequence[Shape], body_poses: np.ndarray) -> np.ndarray:
    """float64 ``[len(shapes), 7]``: the world pose of every shape, its body's world pose
    (``body_poses[shape.body]``) composed with the shape's pose in that body."""
    if not shapes:
        return np.zeros((0, POSE_SIZE))
    body_poses = np.asarray(body_poses, dtype=np.float64)
    rows = np.array([shape.body for shape in shapes])
    local = np.array([(*shape.position, *shape.quaternion) for shape in shapes], dtype=np.float64)
    return compose_poses(body_poses[rows], local)


# ---------------------------------------------------------------------------------------------
# pybullet-envs-gymnasium


@dataclass(frozen=True)
class _MjcfGeom:
    """What pybullet's ``getVisualShapeData`` leaves out about one MJCF geom."""

    name: str
    kind: str
    fromto_direction: tuple[float, float, float] | None
    """``to - from`` (m) in the geom's body frame, for ``fromto`` geoms."""
    radius: float | None


def _mjcf_geoms(xml_path: str) -> list[_MjcfGeom] | None:
    """The geoms of an MJCF file in document order, which is the order pybullet loads them
    (and ``getVisualShapeData`` lists them) in. A ``fromto`` is in the geom's body frame,
    which pybullet keeps as the link frame, unless the file says ``coordinate="global"``:
    then it is in the world frame, the body frame too only while no body is rotated (as in
    the Bullet envs' files); a file that rotates one gives None."""
    root = ElementTree.parse(xml_path).getroot()
    worldbody = root.find("worldbody")
    if worldbody is None:
        return None
    compiler = root.find("compiler")
    global_coordinates = compiler is not None and compiler.get("coordinate") == "global"
    rotation_attributes = ("quat", "axisangle", "euler", "xyaxes", "zaxis")
    if global_coordinates and any(
        body.get(attribute) for body in worldbody.iter("body") for attribute in rotation_attributes
    ):
        return None
    geoms = []
    for index, element in enumerate(worldbody.iter("geom")):
        fromto = element.get("fromto")
        direction = None
        if fromto is not None:
            values = [float(value) for value in fromto.split()]
            direction = (values[3] - values[0], values[4] - values[1], values[5] - values[2])
        size = element.get("size")
        radius = float(size.split()[0]) if size else None
        geoms.append(_MjcfGeom(element.get("name") or f"geom{index}", element.get("type", "sphere"), direction, radius))
    return geoms


_BULLET_REVOLUTE, _BULLET_PRISMATIC = 0, 1  # pybullet.JOINT_REVOLUTE, JOINT_PRISMATIC
_BULLET_FIXED = 4  # pybullet.JOINT_FIXED
# pybullet.GEOM_* ids (mesh 5, plane 6 are not drawn)
_BULLET_SPHERE, _BULLET_BOX, _BULLET_CYLINDER, _BULLET_CAPSULE = 2, 3, 4, 7


@dataclass(frozen=True)
class BulletLayout:
    """Which bodies and joints make up the robot's state, found once (the model never changes)."""

    bodies: tuple[int, ...]
    joints: tuple[tuple[int, ...], ...]
    """Per body, the indices of its one-degree-of-freedom (revolute, prismatic) joints."""
    joint_count: int
    camera_target: bool
    """Whether the robot keeps ``body_real_xyz``, the point the render camera looks at."""

    @property
    def state_size(self) -> int:
        return 13 * len(self.bodies) + 2 * self.joint_count + (3 if self.camera_target else 0)


class BulletProbe:
    """Probe of a pybullet-envs-gymnasium MJCF env (a single-robot ``MJCFBaseBulletEnv``).

    State layout (float64): for each robot body (``robot.objects`` order) 13 numbers: base
    position xyz (m), base quaternion wxyz, base linear velocity xyz (m/s), base angular
    velocity xyz (rad/s); then the positions of every revolute/prismatic joint (rad or m; bodies
    in order, joints by index), then their velocities in the same order; then, for the
    locomotion robots, the render camera's target ``robot.body_real_xyz`` (m). Bullet reports a
    base's pose at its inertial frame and reset takes it there too, so the pair round-trips.

    The camera target is recorded rather than recomputed because the env computes it in
    ``step`` from pybullet's cached link poses, which lag the joints by one physics substep
    (the cache is refreshed before the substep integrates): recomputed from the restored
    joints it is a centimetre off, and the checkered floor shifts in the image.

    The env must have been reset before the probe is used (pybullet connects and loads the
    robot on the first reset); the layout is found at the first call and kept.
    """

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        self._layout: BulletLayout | None = None
        self._shapes: list[Shape] | None = None
        self._rows: tuple[tuple[int, int], ...] = ()

    @property
    def _client(self) -> Any:
        client = getattr(self.env.unwrapped, "_p", None)
        if client is None or getattr(self.env.unwrapped, "physicsClientId", -1) < 0:
            raise RuntimeError("reset the Bullet env before using its simulator probe (pybullet connects on reset)")
        return client

    def _find_layout(self) -> BulletLayout:
        if self._layout is None:
            client = self._client
            bodies = tuple(int(body) for body in np.atleast_1d(self.env.unwrapped.robot.objects))
            joints = []
            for body in bodies:
                movable = []
                for joint in range(client.getNumJoints(body)):
                    joint_type = client.getJointInfo(body, joint)[2]
                    if joint_type in (_BULLET_REVOLUTE, _BULLET_PRISMATIC):
                        movable.append(joint)
                    elif joint_type != _BULLET_FIXED:
                        raise ValueError(f"joint {joint} of body {body} has type {joint_type}: not supported")
                joints.append(tuple(movable))
            camera_target = hasattr(self.env.unwrapped.robot, "body_real_xyz")
            joint_count = sum(len(body_joints) for body_joints in joints)
            self._layout = BulletLayout(bodies, tuple(joints), joint_count, camera_target)
        return self._layout

    @property
    def layout(self) -> BulletLayout:
        """The robot's bodies and joints, in state order."""
        return self._find_layout()

    @property
    def links(self) -> tuple[tuple[int, int], ...]:
        """(pybullet body id, link index; -1 for the base) of every :meth:`body_poses` row."""
        return self._rows_and_shapes()[0]

    @property
    def state_size(self) -> int:
        return self._find_layout().state_size

    def capture(self) -> np.ndarray:
        """One row of the state layout above: 3 native calls per body."""
        layout = self._find_layout()
        client = self._client
        values: list[float] = []
        positions: list[float] = []
        velocities: list[float] = []
        for body, joints in zip(layout.bodies, layout.joints, strict=True):
            position, (x, y, z, w) = client.getBasePositionAndOrientation(body)
            linear, angular = client.getBaseVelocity(body)
            values += position
            values += (w, x, y, z)
            values += linear
            values += angular
            if joints:
                for joint_state in client.getJointStates(body, joints):
                    positions.append(joint_state[0])
                    velocities.append(joint_state[1])
        values += positions
        values += velocities
        if layout.camera_target:
            values.extend(self.env.unwrapped.robot.body_real_xyz)
        return np.array(values, dtype=np.float64)

    def restore(self, state: np.ndarray) -> None:
        """Write the state, then recompute what the robot derives from it (``calc_state()``:
        pose, speed and target fields) and put back the recorded camera target."""
        layout = self._find_layout()
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (layout.state_size,):
            raise ValueError(f"state has shape {state.shape}; this env's states have shape ({layout.state_size},)")
        client = self._client
        joints_start = 13 * len(layout.bodies)
        joint_positions = state[joints_start : joints_start + layout.joint_count]
        joint_velocities = state[joints_start + layout.joint_count : joints_start + 2 * layout.joint_count]
        joint_offset = 0
        for index, (body, joints) in enumerate(zip(layout.bodies, layout.joints, strict=True)):
            row = state[13 * index : 13 * (index + 1)].tolist()
            client.resetBasePositionAndOrientation(body, row[0:3], wxyz_to_xyzw(row[3:7]))
            client.resetBaseVelocity(body, row[7:10], row[10:13])
            for offset, joint in enumerate(joints):
                value = float(joint_positions[joint_offset + offset])
                velocity = float(joint_velocities[joint_offset + offset])
                client.resetJointState(body, joint, value, velocity)
            joint_offset += len(joints)
        unwrapped = self.env.unwrapped
        robot = unwrapped.robot
        robot.calc_state()
        if layout.camera_target:
            robot.body_real_xyz = state[-3:].copy()
        if hasattr(unwrapped, "potential"):  # the next step's progress reward starts from here
            unwrapped.potential = robot.calc_potential()

    def _rows_and_shapes(self) -> tuple[tuple[tuple[int, int], ...], list[Shape]]:
        if self._shapes is None:
            self._rows, self._shapes = _bullet_shapes(self._client, self.env.unwrapped.robot, self._find_layout())
        return self._rows, self._shapes

    def shapes(self) -> list[Shape]:
        """The robot's visual shapes, each in its link's inertial frame (the frame pybullet
        gives link poses and visual frames in). Meshes are left out: pybullet gives their
        scale, not their size."""
        return list(self._rows_and_shapes()[1])

    def body_poses(self) -> np.ndarray:
        """World pose of each (body, link) row of :meth:`shapes` at its inertial frame; the
        links' forward kinematics is recomputed, so it is right right after :meth:`restore`."""
        rows, _ = self._rows_and_shapes()
        client = self._client
        poses = np.empty((len(rows), POSE_SIZE))
        links_by_body: dict[int, list[tuple[int, int]]] = {}
        for row, (body, link) in enumerate(rows):
            if link == -1:
                position, orientation = client.getBasePositionAndOrientation(body)
                poses[row] = (*position, *xyzw_to_wxyz(orientation))
            else:
                links_by_body.setdefault(body, []).append((row, link))
        for body, row_links in links_by_body.items():
            states = client.getLinkStates(body, [link for _, link in row_links], computeForwardKinematics=True)
            for (row, _), link_state in zip(row_links, states, strict=True):
                poses[row] = (*link_state[0], *xyzw_to_wxyz(link_state[1]))
        return poses


def _bullet_shapes(client: Any, robot: Any, layout: BulletLayout) -> tuple[tuple[tuple[int, int], ...], list[Shape]]:
    """Shapes of the robot's bodies from ``getVisualShapeData``, plus the (body, link) of each
    pose row. pybullet gives box dimensions as full extents and capsules/cylinders as
    (length, radius); a visual frame is relative to the link's inertial frame. For MJCF
    ``fromto`` geoms the reported frame lacks the axis, which comes from the MJCF file."""
    import pybullet_data

    visuals = [visual for body in layout.bodies for visual in client.getVisualShapeData(body)]
    model_xml = getattr(robot, "model_xml", None)
    geoms = _mjcf_geoms(os.path.join(pybullet_data.getDataPath(), "mjcf", model_xml)) if model_xml else None
    if geoms is not None and len(geoms) != len(visuals):
        geoms = None  # the file and the loaded model disagree: trust only pybullet
    rows: dict[tuple[int, int], int] = {}
    shapes: list[Shape] = []
    for index, visual in enumerate(visuals):
        body, link, geometry, dimensions = int(visual[0]), int(visual[1]), int(visual[2]), visual[3]
        position = tuple(float(value) for value in visual[5])
        quaternion = xyzw_to_wxyz(visual[6])
        rgba = tuple(float(value) for value in visual[7])
        geom = geoms[index] if geoms is not None else None
        if geometry == _BULLET_SPHERE:
            kind, size = "sphere", (float(dimensions[0]),)
        elif geometry == _BULLET_BOX:
            kind, size = "box", tuple(0.5 * float(value) for value in dimensions[:3])
        elif geometry in (_BULLET_CAPSULE, _BULLET_CYLINDER):
            kind = "capsule" if geometry == _BULLET_CAPSULE else "cylinder"
            length, radius = float(dimensions[0]), float(dimensions[1])
            size = (radius, 0.5 * length)
            if geom is not None and geom.fromto_direction is not None:
                matches = geom.kind == kind and geom.radius is not None and abs(geom.radius - radius) < 1e-6
                if not matches or abs(float(np.linalg.norm(geom.fromto_direction)) - length) > 1e-6:
                    raise ValueError(f"{model_xml}: geom {geom.name!r} does not match pybullet's visual shape {index}")
                inertial_orientation = xyzw_to_wxyz(client.getDynamicsInfo(body, link)[4])
                quaternion = tuple(
                    quaternion_multiply(
                        quaternion_conjugate(np.array(inertial_orientation)),
                        np.array(quaternion_from_z_axis(geom.fromto_direction)),
                    ).tolist()
                )
        else:  # plane (the floor), mesh (size unknown), heightfield
            continue
        if min(size) <= 0:
            continue
        if geom is not None:
            name = geom.name
        elif link == -1:
            name = client.getBodyInfo(body)[0].decode()
        else:
            name = client.getJointInfo(body, link)[12].decode()
        row = rows.setdefault((body, link), len(rows))
        shapes.append(Shape(row, kind, size, position, quaternion, rgba, name))  # type: ignore[arg-type]
    return tuple(rows), shapes


def _bullet_supported(env: gym.Env) -> bool:
    """The robots whose shapes were checked against pybullet's own link boxes: the Ant,
    HalfCheetah, Hopper and Walker2D locomotion envs and the inverted pendulum (swing-up too,
    the same model). Not the humanoids (their multi-geom links do not match yet, and the
    flag-run ones have a flag and a cube besides), the double pendulum or the manipulators."""
    env_bases = sys.modules.get("pybullet_envs_gymnasium.env_bases")
    if env_bases is None or not isinstance(env.unwrapped, env_bases.MJCFBaseBulletEnv):
        return False
    robot = getattr(env.unwrapped, "robot", None)
    locomotors = sys.modules.get("pybullet_envs_gymnasium.robot_locomotors")
    pendula = sys.modules.get("pybullet_envs_gymnasium.robot_pendula")
    supported: tuple[type, ...] = ()
    if locomotors is not None:
        supported += (locomotors.Ant, locomotors.HalfCheetah, locomotors.Hopper, locomotors.Walker2D)
    if pendula is not None:
        supported += (pendula.InvertedPendulum,)
    return isinstance(robot, supported)


# ---------------------------------------------------------------------------------------------
# gymnasium MuJoCo


class MujocoProbe:
    """Probe of a gymnasium ``MujocoEnv``. State layout: ``qpos`` then ``qvel`` (float64,
    ``nq + nv``); restore goes through ``env.unwrapped.set_state``, which runs ``mj_forward``,
    so every derived pose follows. There is no camera state to restore: gymnasium renders
    these envs from a free camera that tracks nothing (its ``lookat`` comes from the camera
    config, or for Ant and HalfCheetah from the geoms at the env's first render)."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        unwrapped: Any = env.unwrapped
        self._model = unwrapped.model
        self._data = unwrapped.data
        self._position_size = int(self._model.nq)
        self._shapes, self._bodies = _mujoco_shapes(self._model)
        import mujoco

        self._kinematics = mujoco.mj_kinematics
        self._scratch = mujoco.MjData(self._model)

    @property
    def state_size(self) -> int:
        return self._position_size + int(self._model.nv)

    def capture(self) -> np.ndarray:
        return np.concatenate((self._data.qpos, self._data.qvel))

    def restore(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_size,):
            raise ValueError(f"state has shape {state.shape}; this env's states have shape ({self.state_size},)")
        unwrapped: Any = self.env.unwrapped
        unwrapped.set_state(state[: self._position_size], state[self._position_size :])

    def shapes(self) -> list[Shape]:
        """The model's geoms, less the world body's (the floor) and those in groups a default
        render hides (3 and up). Geom frames are relative to the body frame (``xpos``/``xquat``)."""
        return list(self._shapes)

    def body_poses(self) -> np.ndarray:
        """Forward kinematics of the current ``qpos``, in scratch data of this probe's own.

        Not the env's ``data.xpos``: after ``env.step`` that lags ``qpos`` by one physics
        substep (``mj_step`` computes positions before it integrates), and running
        ``mj_kinematics`` on the env's data would change what it renders next."""
        self._scratch.qpos[:] = self._data.qpos
        self._scratch.mocap_pos[:] = self._data.mocap_pos
        self._scratch.mocap_quat[:] = self._data.mocap_quat
        self._kinematics(self._model, self._scratch)
        return np.concatenate((self._scratch.xpos[self._bodies], self._scratch.xquat[self._bodies]), axis=1)


_MUJOCO_KINDS: dict[int, ShapeKind] = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}
_MUJOCO_MESH = 7  # mjGEOM_MESH; 0 plane, 1 heightfield
_MUJOCO_SIZE_COUNT = {"sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3, "box": 3}
_MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


def _mujoco_shapes(model: Any) -> tuple[list[Shape], np.ndarray]:
    """Shapes of the model's geoms and the MuJoCo body id of every pose row. A mesh becomes
    the box of its bounding box (``geom_aabb``: centre and half sizes in the geom frame).
    The colour is the material's where the geom keeps the default rgba, as MuJoCo renders it."""
    import mujoco

    shapes: list[Shape] = []
    rows: dict[int, int] = {}
    for geom in range(model.ngeom):
        body = int(model.geom_bodyid[geom])
        geometry = int(model.geom_type[geom])
        if body == 0 or int(model.geom_group[geom]) >= 3:
            continue
        position = np.array(model.geom_pos[geom], dtype=np.float64)
        quaternion = np.array(model.geom_quat[geom], dtype=np.float64)
        if geometry in _MUJOCO_KINDS:
            kind = _MUJOCO_KINDS[geometry]
            size = tuple(float(value) for value in model.geom_size[geom][: _MUJOCO_SIZE_COUNT[kind]])
        elif geometry == _MUJOCO_MESH:
            kind = "box"
            centre, half_size = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
            position = position + quaternion_rotate(quaternion, centre)
            size = tuple(float(value) for value in half_size)
        else:
            continue
        if min(size) <= 0:
            continue
        rgba = tuple(float(value) for value in model.geom_rgba[geom])
        material = int(model.geom_matid[geom])
        if material >= 0 and np.allclose(rgba, _MUJOCO_DEFAULT_RGBA):
            rgba = tuple(float(value) for value in model.mat_rgba[material])
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or f"geom{geom}"
        row = rows.setdefault(body, len(rows))
        shapes.append(
            Shape(row, kind, size, tuple(position.tolist()), tuple(quaternion.tolist()), rgba, name)  # type: ignore[arg-type]
        )
    return shapes, np.array(list(rows), dtype=np.int64)


def _mujoco_supported(env: gym.Env) -> bool:
    mujoco_env = sys.modules.get("gymnasium.envs.mujoco.mujoco_env")
    return mujoco_env is not None and isinstance(env.unwrapped, mujoco_env.MujocoEnv)


def probe_for(env: gym.Env) -> SimulatorProbe | None:
    """The probe of ``env``'s simulator, or None for an env this module cannot redraw.

    Only modules already imported are consulted (an env of a simulator that was never
    imported cannot be one of its envs), so asking never loads pybullet or MuJoCo."""
    if _mujoco_supported(env):
        return MujocoProbe(env)
    if _bullet_supported(env):
        return BulletProbe(env)
    return None
