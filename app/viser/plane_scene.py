"""The plane drawn large in viser's 3D canvas, seen from above: the lesson page's main view.

The side panel's uPlot chart is exact but small; the canvas has the room. Points sit at
(A-hat, d x Y_MAGNIFICATION, 0), as in rerun's view (+d upward, the +/-0.2 band readable), in
the same class colours, with the clip lines, their shaded regions, the faint other rule,
axes and tick labels, all from :mod:`ppg_viz.plane_geometry` (imported as ``geometry``).
"""

from __future__ import annotations

import numpy as np

from ppg_core.plane import classify_points

from .. import plane_geometry as geometry
from ..palette import AXIS_LINE, CLASS_COLOURS, CLIP_LINE, CLIP_REGION, REFERENCE_LINE
from ..plane_geometry import PlaneLines


def _rgb(rgba: tuple[int, int, int, int]) -> tuple[int, int, int]:
    return rgba[0], rgba[1], rgba[2]


def _in_scene(points, depth: float) -> np.ndarray:
    """Plane points ``(A, d)`` as scene positions ``(A, d x geometry.Y_MAGNIFICATION, depth)``."""
    xy = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    return np.column_stack([xy[:, 0], xy[:, 1] * geometry.Y_MAGNIFICATION, np.full(xy.shape[0], depth, np.float32)])


class PlaneScene:
    """Draws one snapshot at a time in a viser server's scene."""

    def __init__(self, server) -> None:
        self.server = server
        self.scene = server.scene
        server.initial_camera.position = (-1.0, 0.0, 13.0)
        server.initial_camera.look_at = (-1.0, 0.0, 0.0)
        server.initial_camera.up = (0.0, 1.0, 0.0)
        self.scene.set_up_direction("+y")
        self._draw_axes()
        self.points_shown = 0

    def _draw_axes(self) -> None:
        scene = self.scene
        axes = np.stack([_in_scene(segment, 0.0) for segment in geometry.axis_segments()])
        scene.add_line_segments("/plane/axes", axes, colors=_rgb(AXIS_LINE), thickness=0.03)
        for value in geometry.X_TICKS:
            scene.add_label(
                f"/plane/ticks/x{value:g}",
                geometry.x_tick_label(value),
                position=(value, -0.25, 0.0),
                anchor="top-center",
            )
        for value in geometry.Y_TICKS:
            scene.add_label(
                f"/plane/ticks/y{value}",
                geometry.y_tick_label(value),
                position=(0.1, value * geometry.Y_MAGNIFICATION, 0.0),
                anchor="center-left",
            )
        scene.add_label("/plane/ticks/x_name", "A-hat", position=(geometry.X_EXTENT - 0.6, -0.7, 0.0))
        scene.add_label(
            "/plane/ticks/y_name",
            "d = log pi - log pi_old",
            position=(0.1, (geometry.Y_EXTENT + 0.06) * geometry.Y_MAGNIFICATION, 0.0),
        )

    def show(
        self, advantages: np.ndarray, log_ratio: np.ndarray, lines: PlaneLines, highlight: np.ndarray | None
    ) -> None:
        """One snapshot: the points by class under ``lines.rule``, its lines, and ``highlight`` ringed."""
        scene = self.scene
        upper, lower = lines.lines(lines.rule)
        classes = classify_points(advantages, log_ratio, upper_line=upper, lower_line=lower)
        colours = np.zeros((classes.shape[0], 3), dtype=np.uint8)
        for class_id, rgba in CLASS_COLOURS.items():
            colours[classes == class_id] = _rgb(rgba)
        d = np.clip(log_ratio, -1.5 * geometry.Y_EXTENT, 1.5 * geometry.Y_EXTENT)  # a runaway stays on screen
        points = _in_scene(np.stack([advantages, d], axis=1), 0.01)
        scene.add_point_cloud("/plane/points", points, colours, point_size=0.07, point_shape="circle")
        marked = np.asarray(highlight, dtype=bool) if highlight is not None else np.zeros(0, dtype=bool)
        scene.add_point_cloud(
            "/plane/highlight",
            points[marked] + np.array([0, 0, -0.005], dtype=np.float32)
            if marked.any()
            else np.zeros((1, 3), np.float32),
            (0, 0, 0),
            point_size=0.14,
            point_shape="circle",
            visible=bool(marked.any()),
        )
        self._draw_rule("/plane/clip", upper, lower, _rgb(CLIP_LINE), 0.04, shade=True)
        self._draw_rule("/plane/faint", *lines.faint_lines(), _rgb(REFERENCE_LINE), 0.025, shade=False)
        self.points_shown += 1

    def _draw_rule(self, name: str, upper: float, lower: float, colour, thickness: float, *, shade: bool) -> None:
        scene = self.scene
        segments = [_in_scene(segment, 0.02) for segment in geometry.clip_segments(upper, lower).values()]
        if segments:
            scene.add_line_segments(f"{name}/lines", np.stack(segments), colors=colour, thickness=thickness)
        else:
            scene.add_line_segments(f"{name}/lines", np.zeros((1, 2, 3), np.float32), colors=colour, visible=False)
        if not shade:
            return
        regions = geometry.clip_regions(upper, lower)
        for index in range(2):
            if index < len(regions):
                left, right, bottom, top = regions[index]
                corners = [(left, bottom), (right, bottom), (right, top), (left, top)]
                scene.add_mesh_simple(f"{name}/region_{index}", _in_scene(corners, -0.02), np.array([[0, 1, 2], [0, 2, 3]]),
                                      color=_rgb(CLIP_REGION), opacity=0.25, side="double")  # fmt: skip
            else:
                scene.add_mesh_simple(f"{name}/region_{index}", np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]),
                                      visible=False)  # fmt: skip
