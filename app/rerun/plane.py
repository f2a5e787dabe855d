"""The advantage-policy plane's fixed parts in rerun: class annotation, display transform, axes,
and a rule's clip lines with their shaded regions (docs/recording.md, entities under ``plane``).

Stored values are the raw ones (x = A-hat, y = d); the display flips and magnifies y with an
entity transform on ``plane``, so +d is drawn upward and the +/-0.2 band is readable. The
shapes come from :mod:`ppg_viz.plane_geometry`, as the viser views' do.
"""

from __future__ import annotations

import textwrap
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from ppg_core.plane import PointClass
from ppg_core.settings import KeepSchedule

from ..palette import AXIS_LINE, CLASS_COLOURS, CLIP_LINE, CLIP_REGION, REFERENCE_LINE
from ..plane_geometry import (
    X_EXTENT,
    X_TICKS,
    Y_EXTENT,
    Y_MAGNIFICATION,
    Y_TICKS,
    PlaneLines,
    axis_segments,
    clip_regions,
    clip_segments,
    hatch,
    reference_rules,
    x_tick_label,
    y_tick_label,
)

if TYPE_CHECKING:
    from .live import HeldStream

PLANE_LABEL_AT = np.array([[0.0, Y_EXTENT + 0.09]], np.float32)
"""Where a plane's label is drawn (a run's, a grid run's): centred above the axes' top end, in
the room the view keeps there (:data:`ppg_viz.rerun.blueprint.LABEL_MARGIN`)."""
LABEL_LINE_CHARS = 52
"""A label's longest line: rerun wraps no label (it draws each of its lines centred on its point
and cuts what overflows the view); 52 characters (about 300 pixels) fit a plane view 400 pixels wide
(tests/test_browser.py sees it at 1280x800)."""
LABEL_LINES = 2
"""A label's most lines: the room above the axes holds two in the smallest plane view."""


def wrap(text: str) -> list[str]:
    """``text`` in lines of at most :data:`LABEL_LINE_CHARS`, broken between words only ("roll-out" stays whole)."""
    return textwrap.wrap(text, LABEL_LINE_CHARS, break_on_hyphens=False)


def label_text(text: str) -> str:
    """``text`` broken into lines that fit a plane view (its own line breaks kept), the end of a
    longer one cut with "..."."""
    lines = [line for paragraph in text.splitlines() for line in wrap(paragraph) or [""]]
    if len(lines) > LABEL_LINES:
        rest = " ".join(lines[LABEL_LINES - 1 :])
        lines = [*lines[: LABEL_LINES - 1], textwrap.shorten(rest, LABEL_LINE_CHARS, placeholder=" ...")]
    return "\n".join(lines)


def label_points(texts: list[str], colour: tuple[int, ...] = AXIS_LINE) -> dict[str, Any]:
    """The ``Points2D`` fields of the plane's label, one text per row (``Points2D(**...)`` or ``.columns``)."""
    count = len(texts)
    return {
        "positions": np.tile(PLANE_LABEL_AT, (count, 1)),
        "labels": [label_text(text) for text in texts],
        "show_labels": [True] * count,
        "radii": np.full(count, -0.1, np.float32),
        "colors": np.tile(np.array(colour, np.uint8), (count, 1)),
    }


def last_kept_epoch(epoch: int, kept: KeepSchedule) -> int:
    """The latest epoch up to ``epoch`` whose cloud run.rrd keeps (epoch 0 always is)."""
    return next(earlier for earlier in range(epoch, -1, -1) if kept.keeps(earlier))


def kept_elsewhere_label(epoch: int, kept: KeepSchedule) -> str:
    """The replayed plane's label at an epoch whose cloud run.rrd does not keep: whose points it draws."""
    return (
        f"epoch {epoch}: run.rrd keeps no cloud of it\n"
        f"the points are epoch {last_kept_epoch(epoch, kept)}'s (kept: {kept.describe()})"
    )


TICK_HEIGHT = 0.012
"""Half-length of an A tick, in d units."""
TICK_WIDTH = 0.06
"""Half-length of a d tick, in A-hat units."""


def log_plane_frame(recording: rr.RecordingStream | HeldStream, *, root: str = "plane") -> None:
    """The class names and colours, the display transform, the axes and their tick labels (static).

    ``root`` is the plane's entity: ``plane`` in a run's recording, a run's own
    ``runs/<env>/<algo>/s<seed>/plane`` in a grid's (:mod:`ppg_viz.experiments.grid_live`).
    """
    annotation = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=class_id, label=name, color=CLASS_COLOURS[class_id]))
        for class_id, name in PointClass.NAMES.items()
    ]
    recording.log(root, rr.AnnotationContext(annotation), static=True)
    # Display transform: +d upward and magnified; stored values stay raw.
    recording.log(root, rr.Transform3D(scale=[1.0, -Y_MAGNIFICATION, 1.0]), static=True)
    strips = [list(segment) for segment in axis_segments()]
    strips += [[(x, -TICK_HEIGHT), (x, TICK_HEIGHT)] for x in X_TICKS]
    strips += [[(-TICK_WIDTH, y), (TICK_WIDTH, y)] for y in Y_TICKS]
    recording.log(
        f"{root}/axes/lines", rr.LineStrips2D(strips, colors=[AXIS_LINE], radii=[-0.75], draw_order=1.0), static=True
    )
    labels = [x_tick_label(x) for x in X_TICKS] + [y_tick_label(y) for y in Y_TICKS] + ["A-hat", "d"]
    positions = (
        [(x, -3 * TICK_HEIGHT) for x in X_TICKS]
        + [(-3 * TICK_WIDTH, y) for y in Y_TICKS]
        + [(X_EXTENT, -4 * TICK_HEIGHT), (0.25, Y_EXTENT)]
    )
    recording.log(
        f"{root}/axes/labels",
        rr.Points2D(positions, labels=labels, show_labels=True, radii=[-0.5], colors=[AXIS_LINE], draw_order=1.0),
        static=True,
    )


def log_clip(recording: rr.RecordingStream | HeldStream, lines: PlaneLines, *, root: str = "plane") -> None:
    """A run's clip lines and shaded regions under ``lines.rule``, the other rules' lines faintly (under ``root``)."""
    upper, lower = lines.lines(lines.rule)
    segments = clip_segments(upper, lower)
    for name in ("upper", "lower"):
        if name in segments:
            recording.log(
                f"{root}/clip/{name}",
                rr.LineStrips2D([segments[name]], colors=[CLIP_LINE], radii=[-1.25], draw_order=3.0),
            )
        else:
            recording.log(f"{root}/clip/{name}", rr.Clear(recursive=False))
    if segments:
        shading = [strip for box in clip_regions(upper, lower) for strip in hatch(box)]
        recording.log(
            f"{root}/clip/regions", rr.LineStrips2D(shading, colors=[CLIP_REGION], radii=[-0.75], draw_order=0.5)
        )
        recording.log(
            f"{root}/clip/labels",
            rr.Points2D(
                [(X_EXTENT * 0.55, (upper + Y_EXTENT) / 2), (-X_EXTENT * 0.55, (lower - Y_EXTENT) / 2)],
                labels=["Q1 clipped: zero gradient", "Q3 clipped: zero gradient"],
                show_labels=True,
                radii=[-0.1],
                colors=[CLIP_LINE],
                draw_order=0.6,
            ),
        )
    else:
        recording.log(f"{root}/clip/regions", rr.Clear(recursive=False))
        recording.log(f"{root}/clip/labels", rr.Clear(recursive=False))
    for rule in reference_rules(lines.rule):
        for name, segment in clip_segments(*lines.lines(rule)).items():
            recording.log(
                f"{root}/reference/{rule.name}/{name}",
                rr.LineStrips2D([segment], colors=[REFERENCE_LINE], radii=[-0.75], draw_order=2.0),
            )
