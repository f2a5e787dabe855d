"""The rerun viewer's layout for a run: the plane big on the left, curves and the robot on the right.

The layout ships inside every recording as its default blueprint (docs/recording.md), so a
stock ``rerun run.rrd`` opens the same view as ``ppg-viz replay``.

Every time-series panel opens on the whole run (:func:`curves`): rerun's own default shows
about 1,000 timeline units around the time cursor once a timeline spans more than 2,000,
which on the ``update`` timeline is a dozen epochs. No panel draws a legend, which in a
small panel covers its curves: each panel's name says which line is which colour.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.api import VisualizerLike
from rerun.encodings import EntityPathLike

from ppg_core.plane import PointClass
from ppg_core.records import SnapshotPoints

from ..palette import CLASS_COLOURS, RETURN_COLOURS, Rgba
from ..plane_geometry import X_EXTENT, Y_EXTENT, Y_MAGNIFICATION

WHOLE_TIMELINE = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
"""A time axis from the timeline's first point to its latest: it grows with a live run and
shows a whole file in replay, wherever the time cursor is."""

LABEL_MARGIN = 0.17
"""Room above the axes' top end (in d units) for the plane's label (:data:`ppg_viz.rerun.plane.PLANE_LABEL_AT`)."""


PLANE_SHARE, SIDE_SHARE = 1.7, 2.0
"""The plane's and the side column's shares of the width: the plane is drawn as tall as the view."""
SIDE_ROWS: dict[str, float] = {"objective": 1.0, "kl": 1.0, "counts": 1.0, "small": 1.2, "tabs": 0.9}
"""The side column's rows, top to bottom, and their shares of its height: one full-width row per
curve whose name is long, then a row of :data:`SMALL_PANELS`, then the tabs (events, config, per epoch)."""
SMALL_PANELS: dict[str, float] = {"entropy": 1.1, "return": 1.0, "robot": 0.9}
"""The small row's panels, left to right, and their shares of its width."""


TOKEN_LINE = 16
"""Tokens per line in an LLM trainer's completions view (``ppg_viz.trl.token_map``): a longer
completion wraps, as text does, so the view's width is fixed."""
TOKEN_VIEW_BOUNDS = ((-0.5, TOKEN_LINE + 0.5), (-0.5, 24.0))
"""That view's x and y range: a line of tokens across, the first completions down (+y is down)."""


def plane_bounds() -> rrb.VisualBounds2D:
    """What a plane view shows: the drawn axes and clip regions, a margin around them and room
    above for the label, d magnified for display. The bounds are in the view's own frame, where
    +y is down: the display transform at ``plane`` draws d = +0.6 at y = -6."""
    return rrb.VisualBounds2D(
        x_range=[-X_EXTENT - 0.3, X_EXTENT + 0.3],
        y_range=[-(Y_EXTENT + LABEL_MARGIN) * Y_MAGNIFICATION, (Y_EXTENT + 0.05) * Y_MAGNIFICATION],
    )


def curves(
    name: str,
    *,
    origin: str = "/",
    contents: str | Sequence[str] = "$origin/**",
    colours: Mapping[str, Rgba] | None = None,
) -> rrb.TimeSeriesView:
    """A time-series panel on the whole timeline, zoomable, with no legend.

    ``colours`` (entity path -> colour) colours lines whose recording sets no colour of its own,
    so that ``name`` can say which line is which.
    """
    overrides: dict[EntityPathLike, VisualizerLike] = {
        f"/{path.lstrip('/')}": rr.SeriesLines(colors=[colour]) for path, colour in (colours or {}).items()
    }
    return rrb.TimeSeriesView(
        origin=origin,
        contents=contents,
        name=name,
        axis_x=rrb.TimeAxis(view_range=WHOLE_TIMELINE),
        plot_legend=rrb.PlotLegend(visible=False),
        overrides=overrides or None,
    )


COUNT_COLOURS: dict[str, Rgba] = {
    "counts/q1": CLASS_COLOURS[PointClass.Q1],
    "counts/q2": CLASS_COLOURS[PointClass.Q2],
    "counts/q3": CLASS_COLOURS[PointClass.Q3],
    "counts/q4": CLASS_COLOURS[PointClass.Q4],
    "counts/axis": CLASS_COLOURS[PointClass.AXIS],
    "counts/clip_upper": CLASS_COLOURS[PointClass.Q1_CLIPPED],
    "counts/clip_lower": CLASS_COLOURS[PointClass.Q3_CLIPPED],
    "counts/outside_band": (20, 20, 20, 255),
    **{
        f"counts/reference/{rule}_clip_{side}": (170, 170, 170, 255)
        for rule in ("ppg", "ppo")
        for side in ("upper", "lower")
    },
}
"""The counts in their points' own class colours, so the plane is their key; a library's run's
``outside_band`` black, and its clips under the other rule grey."""


EPOCH_PANELS = (
    ("stop_iteration", "stop iteration"),
    ("explained_variance", "explained variance"),
    ("value_loss", "value loss"),
    ("policy_std", "policy std"),
    ("length", "episode length"),
    ("steps_per_second", "steps per second"),
)
"""The per-epoch tabs: ``epoch/<name>`` and its title."""
TOKEN_EPOCH_PANELS = (
    ("clipped_low_fraction", "clipped low"),
    ("clipped_high_fraction", "clipped high"),
    ("length", "completion length"),
    ("stop_iteration", "steps per batch"),
)
"""An LLM trainer's per-generation-batch tabs."""


def blueprint(
    *, timeline: str = "update", active_plane_tab: int = 0, points: SnapshotPoints = "iteration"
) -> rrb.Blueprint:
    """The layout: the plane big on the left, curves and the robot on the right.

    The plane has two tabs. "snapshot" shows the snapshot at the time cursor: play the
    ``update`` timeline to animate the run. "whole epoch" shows, on the ``epoch`` timeline,
    every iteration of the epoch at the cursor at once (a range query over that epoch),
    so selecting an epoch shows how its cloud spread iteration by iteration.

    ``points`` is the run's producer's (:class:`ppg_core.records.Producer`): a library's
    minibatch loop (``loss``, ``rollout``: :mod:`ppg_viz.api`) names its counts for what they
    are beside SB3's clip fraction and adds the first-step health check; an LLM trainer's
    tokens (``tokens``: :mod:`ppg_viz.trl`) add TRL's clip region and the entropy of each class's
    tokens, draw the reward per generation batch where a robot would be, and give the plane a
    third tab: the snapshot's completions token by token, coloured by class.
    """
    library_run, tokens = points in ("loss", "rollout"), points == "tokens"
    # The views' origin is "/" so that the flip-and-magnify transform logged at "plane" is
    # applied (rerun draws a view in its origin's own frame, ignoring a transform there).
    bounds = plane_bounds()
    snapshot = rrb.Spatial2DView(
        origin="/",
        contents="/plane/**",
        name="plane at the cursor" if tokens else "plane: snapshot at the cursor",
        background=(255, 255, 255, 255),
        visual_bounds=bounds,
    )
    this_epoch = rrb.VisibleTimeRange(
        "epoch", start=rrb.TimeRangeBoundary.cursor_relative(seq=0), end=rrb.TimeRangeBoundary.cursor_relative(seq=0)
    )
    whole_epoch = rrb.Spatial2DView(
        origin="/",
        contents=["/plane/points", "/plane/axes/**"],
        name="whole batch (epoch)" if tokens else "whole epoch (epoch timeline)",
        background=(255, 255, 255, 255),
        visual_bounds=bounds,
        time_ranges=[this_epoch],
    )
    # An LLM trainer's third tab: its completions token by token, coloured by class (ppg_viz.trl.token_map).
    # Three tabs share the plane's width: their names are short enough to fit at 1280 px.
    (left, right), (top, bottom) = TOKEN_VIEW_BOUNDS
    completions = rrb.Spatial2DView(
        origin="/completions",
        name="tokens by class",
        background=(255, 255, 255, 255),
        visual_bounds=rrb.VisualBounds2D(x_range=[left, right], y_range=[top, bottom]),
    )
    plane = rrb.Tabs(snapshot, whole_epoch, *([completions] if tokens else []), active_tab=active_plane_tab)
    counts = curves(
        "counts as the plane; black: |r-1| > eps (SB3's clip_fraction x N); grey: other rule's clips"
        if library_run
        else "token counts as the plane; TRL's clips: upper, lower, region, two-sided; all tokens"
        if tokens
        else "counts per class, in the plane's colours: Q1, Q2, Q3, Q4, on the axis, clipped",
        origin="counts",
        colours=COUNT_COLOURS,
    )
    epoch_panels = TOKEN_EPOCH_PANELS if tokens else EPOCH_PANELS
    per_epoch = [curves(title, origin=f"epoch/{name}") for name, title in epoch_panels]
    side = rrb.Vertical(
        curves("objective: L_pos green, L_neg blue, L red", origin="objective"),
        curves("KL: k1 green, k3 amber, exact red, reverse brown, mean d grey, target dark grey", origin="kl"),
        counts,
        rrb.Horizontal(
            curves("entropy per token" if tokens else "entropy per dimension", origin="entropy"),
            curves(
                "reward per batch" if tokens else "return per epoch",
                origin="epoch/return",
                colours={f"epoch/return/{name}": colour for name, colour in RETURN_COLOURS.items()},
            ),
            curves("TRL clip ratios", origin="trl") if tokens else rrb.Spatial2DView(origin="robot", name="robot"),
            column_shares=list(SMALL_PANELS.values()),
        ),
        rrb.Tabs(
            *([curves("first-step max |d|", origin="health")] if library_run else []),
            rrb.TextLogView(origin="run/events", name="events"),
            rrb.TextDocumentView(origin="run/config", name="config"),
            *per_epoch,
        ),
        row_shares=list(SIDE_ROWS.values()),
    )
    return rrb.Blueprint(
        rrb.Horizontal(plane, side, column_shares=[PLANE_SHARE, SIDE_SHARE]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=timeline),
        collapse_panels=False,
    )
