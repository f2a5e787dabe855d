"""The rerun viewer's layout for a run: the plane big on the left, curves and the robot on the right.

The layout ships inside every recording as its default blueprint (docs/recording.md), so a
stock ``rerun run.rrd`` opens the same view as ``ppg-viz replay``.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from ..plane_geometry import X_EXTENT, Y_EXTENT, Y_MAGNIFICATION


def plane_bounds() -> rrb.VisualBounds2D:
    """What a plane view shows: the drawn axes and clip regions, a margin around them, d magnified for display."""
    return rrb.VisualBounds2D(
        x_range=[-X_EXTENT - 0.3, X_EXTENT + 0.3],
        y_range=[-(Y_EXTENT + 0.05) * Y_MAGNIFICATION, (Y_EXTENT + 0.05) * Y_MAGNIFICATION],
    )


def blueprint(*, timeline: str = "update", active_plane_tab: int = 0, library_run: bool = False) -> rrb.Blueprint:
    """The layout: the plane big on the left, curves and the robot on the right.

    The plane has two tabs. "snapshot" shows the snapshot at the time cursor: play the
    ``update`` timeline to animate the run. "whole epoch" shows, on the ``epoch`` timeline,
    every iteration of the epoch at the cursor at once (a range query over that epoch),
    so selecting an epoch shows how its cloud spread iteration by iteration.

    A library's run (``library_run``, :mod:`ppg_viz.api`) names its counts for what they are
    beside SB3's clip fraction and adds the first-step health check.
    """
    # The views' origin is "/" so that the flip-and-magnify transform logged at "plane" is
    # applied (rerun draws a view in its origin's own frame, ignoring a transform there).
    bounds = plane_bounds()
    snapshot = rrb.Spatial2DView(
        origin="/",
        contents="/plane/**",
        name="snapshot: x = A-hat, y = d = log pi - log pi_old (y x10)",
        background=(255, 255, 255, 255),
        visual_bounds=bounds,
    )
    this_epoch = rrb.VisibleTimeRange(
        "epoch", start=rrb.TimeRangeBoundary.cursor_relative(seq=0), end=rrb.TimeRangeBoundary.cursor_relative(seq=0)
    )
    whole_epoch = rrb.Spatial2DView(
        origin="/",
        contents=["/plane/points", "/plane/axes/**"],
        name="whole epoch: every iteration of the selected epoch (epoch timeline)",
        background=(255, 255, 255, 255),
        visual_bounds=bounds,
        time_ranges=[this_epoch],
    )
    plane = rrb.Tabs(snapshot, whole_epoch, active_tab=active_plane_tab)
    curves = rrb.Vertical(
        rrb.TimeSeriesView(origin="objective", name="objective: L_pos (green), L_neg (blue), L (red)"),
        rrb.TimeSeriesView(origin="kl", name="KL estimators and the early-stop target"),
        rrb.TimeSeriesView(origin="entropy", name="entropy per action dimension"),
        rrb.TimeSeriesView(
            origin="counts",
            name=(
                "counts: quadrants, PPO's clips, outside_band = |r - 1| > eps (SB3's clip_fraction x N)"
                if library_run
                else "quadrant and clip counts"
            ),
        ),
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(origin="robot", name="robot"),
        rrb.TimeSeriesView(origin="epoch/return", name="episode return per epoch"),
        rrb.Tabs(
            *(
                [rrb.TimeSeriesView(origin="health", name="health: largest |d| at each roll-out's first step")]
                if library_run
                else []
            ),
            rrb.TextLogView(origin="run/events", name="events"),
            rrb.TextDocumentView(origin="run/config", name="config"),
            rrb.TimeSeriesView(
                origin="epoch",
                contents=[
                    "epoch/stop_iteration",
                    "epoch/explained_variance",
                    "epoch/policy_std",
                    "epoch/steps_per_second",
                    "epoch/value_loss",
                    "epoch/length",
                ],
                name="epoch",
            ),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(plane, curves, right, column_shares=[2.2, 1.4, 1.4]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="expanded"),
        rrb.TimePanel(state="expanded", timeline=timeline),
        collapse_panels=False,
    )
