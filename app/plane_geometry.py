"""The advantage-policy plane's geometry, one source for every view: rerun's recording, viser's
uPlot charts and viser's 3D canvas all draw from here, so they can never disagree.

Everything is in raw plane coordinates, x = A-hat and y = d = log pi - log pi_old (Fig. 2 of
the paper; docs/recording.md). A view that magnifies d for display (rerun's entity transform,
the 3D canvas) multiplies y by :data:`Y_MAGNIFICATION` itself. A rule's clip lines come from
:meth:`ppg_core.algorithms.ClipRule.thresholds`, the same function that classifies the points
(docs/algorithms.md, "Clip rules").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from ppg_core.algorithms import PPG_CLIP, PPO_CLIP, ClipRule
from ppg_core.settings import Settings

Y_MAGNIFICATION: Final[float] = 10.0
"""Display only: d is drawn 10x taller than A, so the +/-0.2 band spans +/-2 units."""
X_EXTENT: Final[float] = 5.0
"""Half-width of the drawn axes and clip regions, in A-hat units (normalised: most |A| < 5)."""
Y_EXTENT: Final[float] = 0.6
"""Half-height of the drawn axes and clip regions, in d units."""
X_TICKS: Final[tuple[float, ...]] = tuple(float(x) for x in range(-5, 6) if x != 0)
Y_TICKS: Final[tuple[float, ...]] = (-0.6, -0.4, -0.2, 0.2, 0.4, 0.6)

Point = tuple[float, float]
Segment = tuple[Point, Point]
Box = tuple[float, float, float, float]
"""``(x0, x1, y0, y1)``: a rectangle of the plane."""


def reference_rules(rule: ClipRule) -> tuple[ClipRule, ...]:
    """The other rules drawn faintly beside a run's own: PPO's beside PPG's, PPG's beside PPO's,
    both beside a run that clips nothing (VPG, PPG-NCLIP), none beside TRL's ratio clip."""
    if rule.name == "ratio":  # its lines are its own: no other rule shares its settings' meaning
        return ()
    return tuple(other for other in (PPG_CLIP, PPO_CLIP) if other is not rule)


@dataclass(frozen=True)
class PlaneLines:
    """Which clip lines a plane shows: the rule in force and, faintly, another one for comparison."""

    rule: ClipRule
    upper: float
    """PPG's u_b."""
    lower: float
    """PPG's l_b."""
    clip_ratio: float
    """PPO's eps."""
    faint_rule: ClipRule | None = None

    @classmethod
    def of_run(cls, rule: ClipRule, upper: float, lower: float, clip_ratio: float) -> PlaneLines:
        """A run's lines, with the first of its :func:`reference_rules` drawn faintly."""
        references = reference_rules(rule)
        return cls(rule, upper, lower, clip_ratio, faint_rule=references[0] if references else None)

    @classmethod
    def of_settings(cls, rule: ClipRule, settings: Settings) -> PlaneLines:
        """A run's lines under the settings in force (a snapshot's or an epoch's)."""
        return cls.of_run(rule, settings.upper, settings.lower, settings.clip_ratio)

    def lines(self, rule: ClipRule) -> tuple[float, float]:
        """``(upper line, lower line)`` in d under ``rule`` (infinite when it does not clip)."""
        return rule.thresholds(Settings(upper=self.upper, lower=self.lower, clip_ratio=self.clip_ratio))

    def faint_lines(self) -> tuple[float, float]:
        """The faint rule's lines, or ``(inf, -inf)`` (nothing drawn) without one."""
        return self.lines(self.faint_rule) if self.faint_rule is not None else (math.inf, -math.inf)


def clip_segments(upper_line: float, lower_line: float) -> dict[str, Segment]:
    """A rule's clip lines: ``"upper"`` over A >= 0 and ``"lower"`` over A < 0, where finite."""
    segments: dict[str, Segment] = {}
    if math.isfinite(upper_line):
        segments["upper"] = ((0.0, upper_line), (X_EXTENT, upper_line))
    if math.isfinite(lower_line):
        segments["lower"] = ((-X_EXTENT, lower_line), (0.0, lower_line))
    return segments


def clip_regions(upper_line: float, lower_line: float) -> list[Box]:
    """Where a rule's gradient is zero (Fig. 2's shading): A >= 0 above the upper line and
    A < 0 below the lower line, up to the drawn extent; empty where a line is infinite or
    beyond the extent."""
    regions: list[Box] = []
    if math.isfinite(upper_line) and upper_line < Y_EXTENT:
        regions.append((0.0, X_EXTENT, upper_line, Y_EXTENT))
    if math.isfinite(lower_line) and lower_line > -Y_EXTENT:
        regions.append((-X_EXTENT, 0.0, -Y_EXTENT, lower_line))
    return regions


def axis_segments() -> list[Segment]:
    """The two axes: d = 0 across the drawn A range, A = 0 across the drawn d range."""
    return [((-X_EXTENT, 0.0), (X_EXTENT, 0.0)), ((0.0, -Y_EXTENT), (0.0, Y_EXTENT))]


def x_tick_label(value: float) -> str:
    return f"{value:g}"


def y_tick_label(value: float) -> str:
    return f"{value:+.1f}"


def hatch(box: Box, *, spacing: float = 0.2) -> list[Segment]:
    """Diagonal hatching of a box, 45 degrees on a screen that magnifies d by Y_MAGNIFICATION
    (a line there has dd/dA = 1 / Y_MAGNIFICATION): for views whose boxes are outlines only."""
    x0, x1, y0, y1 = box
    if x1 <= x0 or y1 <= y0:
        return []
    aspect = Y_MAGNIFICATION  # dA per unit of d
    strips: list[Segment] = []
    offset = x0 - aspect * (y1 - y0)
    while offset < x1:
        low = max(y0, y0 + (x0 - offset) / aspect)
        high = min(y1, y0 + (x1 - offset) / aspect)
        if high > low:
            strips.append(((offset + aspect * (low - y0), low), (offset + aspect * (high - y0), high)))
        offset += spacing
    return strips
