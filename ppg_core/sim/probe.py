"""What every simulator probe reports: the robot's shapes, and the protocol a probe follows."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from ppg_core.sim.quaternions import compose_poses, quaternion_to_matrix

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


def pose_shapes(shapes: Sequence[Shape], body_poses: np.ndarray) -> np.ndarray:
    """float64 ``[len(shapes), 7]``: the world pose of every shape, its body's world pose
    (``body_poses[shape.body]``) composed with the shape's pose in that body."""
    if not shapes:
        return np.zeros((0, POSE_SIZE))
    body_poses = np.asarray(body_poses, dtype=np.float64)
    rows = np.array([shape.body for shape in shapes])
    local = np.array([(*shape.position, *shape.quaternion) for shape in shapes], dtype=np.float64)
    return compose_poses(body_poses[rows], local)


def half_extents(shape: Shape, rotation: np.ndarray) -> np.ndarray:
    """float64 ``[3]``: how far (m) the shape reaches from its centre along world x, y, z, given
    its world ``rotation`` ``[3, 3]`` (exact for boxes, capsules and spheres, never short for
    cylinders and ellipsoids)."""
    size = np.asarray(shape.size, dtype=np.float64)
    if shape.kind in ("capsule", "cylinder"):
        radius, half_length = size
        return np.abs(rotation[:, 2]) * half_length + radius
    if shape.kind in ("box", "ellipsoid"):
        return np.abs(rotation) @ size
    return np.full(3, size.max() if size.size else 0.0)


def robot_bounds(shapes: Sequence[Shape], body_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``([3], [3])``: the lowest and highest world x, y, z (m) the robot's shapes reach at
    these poses."""
    if not shapes:
        return np.zeros(3), np.zeros(3)
    poses = pose_shapes(shapes, body_poses)
    rotations = quaternion_to_matrix(poses[:, 3:])
    reach = np.array([half_extents(shape, rotation) for shape, rotation in zip(shapes, rotations, strict=True)])
    return (poses[:, :3] - reach).min(axis=0), (poses[:, :3] + reach).max(axis=0)
