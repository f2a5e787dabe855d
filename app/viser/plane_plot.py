"""The advantage-policy plane as a viser uPlot scatter, shared by the control room, the lab and the lessons.

One look everywhere: the classes in the palette's colours and rerun's class names, the run's
clip lines with their clip regions shaded, and optionally the other rule's lines drawn
faintly (which lines: :class:`ppg_viz.plane_geometry.PlaneLines`, as in rerun's view). uPlot wants one x column in ascending order and one y column per series, so each
class is its own series with NaN where a point belongs to another class.
"""

from __future__ import annotations

import math

import numpy as np
import viser.uplot as uplot

from ppg_core.algorithms import PPG_CLIP, PPO_CLIP
from ppg_core.plane import PointClass, classify_points, even_subsample

from ..palette import CLASS_COLOURS, CLIP_LINE, CLIP_REGION, REFERENCE_LINE
from ..plane_geometry import PlaneLines

_REGION_EDGE = 1e3
"""Where the shaded clip regions end: far beyond any d, so they fill to the plot's edge."""


def css(rgba: tuple[int, int, int, int]) -> str:
    red, green, blue, alpha = rgba
    return f"rgba({red}, {green}, {blue}, {alpha / 255:.2f})"


def plane_columns(
    advantages: np.ndarray,
    log_ratio: np.ndarray,
    lines: PlaneLines,
    *,
    max_points: int = 4000,
    highlight: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """uPlot data: sorted x, one y column per class, the two clip lines, the faint rule's two lines,
    and, when ``highlight`` (``[N]`` bool) is given, a column of the highlighted points.

    Classes come from ``classify_points`` under ``lines.rule`` and its bounds, the same
    function rerun's recording uses, so both views colour a point alike.
    """
    advantages = np.asarray(advantages, dtype=np.float32)
    log_ratio = np.asarray(log_ratio, dtype=np.float32)
    chosen = even_subsample(advantages.shape[0], max_points)
    if chosen is not None:
        advantages, log_ratio = advantages[chosen], log_ratio[chosen]
        highlight = None if highlight is None else highlight[chosen]
    order = np.argsort(advantages, kind="stable")  # uPlot wants x ascending
    x32, y32 = advantages[order], log_ratio[order]
    upper, lower = lines.lines(lines.rule)
    classes = classify_points(x32, y32, upper_line=upper, lower_line=lower)
    x, y = x32.astype(np.float64), y32.astype(np.float64)
    columns = [np.where(classes == class_id, y, np.nan) for class_id in PointClass.OF_A_RULE]

    def line(value: float, side: np.ndarray) -> np.ndarray:
        return np.where(side, value if math.isfinite(value) else np.nan, np.nan)

    right = x >= 0
    faint_upper, faint_lower = lines.faint_lines()
    data = [x, *columns, line(upper, right), line(lower, ~right), line(faint_upper, right), line(faint_lower, ~right)]
    if highlight is not None:
        data.append(np.where(np.asarray(highlight)[order], y, np.nan))
    return tuple(data)


def plane_series(highlight_label: str | None = None) -> tuple[uplot.Series, ...]:
    """The series that go with :func:`plane_columns` (x first; a last one for highlighted points if labelled)."""
    series = [uplot.Series(label="A-hat")]
    for class_id in PointClass.OF_A_RULE:
        name, colour = PointClass.NAMES[class_id], css(CLASS_COLOURS[class_id])
        series.append(
            uplot.Series(
                label=name,
                stroke=colour,
                width=0,
                points=uplot.Series_Points(show=True, size=3, space=0, fill=colour, stroke=colour),
            )
        )
    region, line, faint = css(CLIP_REGION), css(CLIP_LINE), css(REFERENCE_LINE)
    no_points = uplot.Series_Points(show=False)
    series += [
        # The clip regions (Fig. 2's shading): above the upper line for A >= 0, below the lower one for A < 0.
        uplot.Series(label="upper clip line", stroke=line, width=2, fill=region, fillTo=_REGION_EDGE, points=no_points),
        uplot.Series(
            label="lower clip line", stroke=line, width=2, fill=region, fillTo=-_REGION_EDGE, points=no_points
        ),
        uplot.Series(label="other rule, upper", stroke=faint, width=1.5, dash=(6, 4), points=no_points),
        uplot.Series(label="other rule, lower", stroke=faint, width=1.5, dash=(6, 4), points=no_points),
    ]
    if highlight_label is not None:
        ring = uplot.Series_Points(
            show=True, size=8, space=0, width=1.5, stroke="rgba(0, 0, 0, 0.9)", fill="rgba(0, 0, 0, 0)"
        )
        series.append(uplot.Series(label=highlight_label, stroke="rgba(0, 0, 0, 0.9)", width=0, points=ring))
    return tuple(series)


def plane_scales(
    log_ratio: np.ndarray, lines: PlaneLines, advantages: np.ndarray | None = None
) -> dict[str, uplot.Scale]:
    """Fixed ranges: a symmetric d range that holds every point and both rules' lines, and
    the A range of the points (the page's auto-ranging misreads the x column at times)."""
    finite = [abs(value) for value in (*lines.lines(PPG_CLIP), *lines.lines(PPO_CLIP)) if math.isfinite(value)]
    largest = float(np.max(np.abs(log_ratio))) if np.asarray(log_ratio).size else 0.0
    limit = max(0.25, 1.1 * largest, 1.15 * max(finite, default=0.0))
    if advantages is None or np.asarray(advantages).size == 0:
        low, high = -3.0, 3.0
    else:
        low, high = float(np.min(advantages)), float(np.max(advantages))
        pad = 0.05 * max(high - low, 1e-3)
        low, high = min(low - pad, -0.5), max(high + pad, 0.5)  # keep the axis A = 0 in view
    return {
        "x": uplot.Scale(time=False, auto=False, range=(low, high)),
        "y": uplot.Scale(auto=False, range=(-limit, limit)),
    }


def add_plane(gui, title: str, lines: PlaneLines, *, aspect: float = 1.3, highlight_label: str | None = None):
    """An empty plane plot in ``gui`` (a viser GUI or a folder/tab of it)."""
    series = plane_series(highlight_label)
    empty = tuple(np.zeros(1) for _ in series)
    return gui.add_uplot(
        empty,
        series,
        title=title,
        scales=plane_scales(np.zeros(1), lines),
        axes=(uplot.Axis(label="A-hat (normalised advantage)"), uplot.Axis(label="d = log pi - log pi_old")),
        aspect=aspect,
    )


def show_plane(
    handle, advantages: np.ndarray, log_ratio: np.ndarray, lines: PlaneLines, highlight: np.ndarray | None = None
) -> None:
    """Put one snapshot into a plot made by :func:`add_plane` (``highlight`` if it was made with a label)."""
    if highlight is None and len(handle.series) > 12:
        highlight = np.zeros(np.asarray(advantages).shape[0], dtype=bool)
    handle.data = plane_columns(advantages, log_ratio, lines, highlight=highlight)
    handle.scales = plane_scales(log_ratio, lines, advantages)


def add_curves(gui, title: str, labels: tuple[str, ...], colours: tuple[str, ...], *, x_label: str = "iteration"):
    """A line plot of a few curves against the policy iteration."""
    series = [uplot.Series(label=x_label)]
    for label, colour in zip(labels, colours, strict=True):
        series.append(uplot.Series(label=label, stroke=colour, width=2, points=uplot.Series_Points(show=False)))
    empty = tuple(np.zeros(1) for _ in series)
    return gui.add_uplot(
        empty,
        tuple(series),
        title=title,
        scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
        axes=(uplot.Axis(label=x_label), uplot.Axis()),
        aspect=2.2,
    )


def curve_columns(*curves: np.ndarray) -> tuple[np.ndarray, ...]:
    """x = 0..n-1 and the curves padded with NaN to the longest (uPlot needs equal lengths)."""
    length = max((len(curve) for curve in curves), default=0)
    padded = [
        np.concatenate([np.asarray(curve, dtype=np.float64), np.full(length - len(curve), np.nan)]) for curve in curves
    ]
    return (np.arange(length, dtype=np.float64), *padded)
