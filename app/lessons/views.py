"""What a lesson shows, as plain data: the view model the lesson page draws.

A lesson is a short text (a markdown file in ``app/lessons/texts/``) and a function from the
learner's bounds (u_b, l_b, dragged on the page) and an iteration to a :class:`PlaneView`: the
points, their classes, the lines to draw, per-iteration curves and a one-line caption. The
builders are in :mod:`ppg_viz.lessons.builders`; the page in :mod:`ppg_viz.lessons.page`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ppg_core.algorithms import NO_CLIP, ClipRule
from ppg_core.plane import PlaneCounts, classify_points
from ppg_core.settings import Settings

from .engine import DemoBatch


@dataclass(frozen=True)
class PlaneView:
    """What the page draws for one step of a lesson."""

    advantages: np.ndarray
    """``[N]`` x = A-hat."""
    log_ratio: np.ndarray
    """``[N]`` y = d."""
    classes: np.ndarray
    """``[N]`` :class:`PointClass` ids under ``rule`` and the learner's bounds."""
    rule: ClipRule
    """Whose clip lines are drawn (and classify the points): PPG_CLIP, PPO_CLIP or NO_CLIP."""
    upper: float
    """PPG's u_b, the learner's."""
    lower: float
    """PPG's l_b, the learner's."""
    clip_ratio: float
    """PPO's eps (its lines are :func:`ppg_core.plane.ppo_clip_lines` of it)."""
    faint_rule: ClipRule | None
    """Another rule whose lines are drawn faintly (PPO's beside PPG's; PPG's beside an
    unclipped run's), or None."""
    shade_clip_regions: bool
    """Shade ``rule``'s clip regions (Fig. 2's blue: ``A >= 0, d > upper line`` and ``A < 0, d < lower line``)."""
    iteration: int
    """The snapshot shown: 0 = before the first step."""
    iteration_range: tuple[int, int]
    """``(first, last)`` iterations this lesson can show; equal where the snapshot is fixed."""
    counts: PlaneCounts
    """Quadrant counts, and clip counts under both rules with the learner's bounds."""
    curves: dict[str, np.ndarray]
    """Per-iteration curves (index = iteration), e.g. ``"clipped"``, ``"kl_k1"``, ``"objective"``; may be empty."""
    marks: dict[str, float]
    """Reference values for the curves, e.g. ``"target_kl"`` (a horizontal line) and
    ``"early_stop_iteration"`` (a vertical one); may be empty."""
    caption: str
    """One line about what is shown right now."""
    disagree: np.ndarray | None
    """``[N]`` bool: the samples PPO's and PPG's rules clip differently (the PPO-vs-PPG lesson only)."""

    @property
    def other_rule_lines(self) -> bool:
        """Whether another rule's lines are drawn faintly."""
        return self.faint_rule is not None


ViewBuilder = Callable[[DemoBatch, float, float, int | None], PlaneView]
"""``(demo, upper, lower, iteration)`` -> the view; bounds already checked."""


@dataclass(frozen=True)
class Lesson:
    key: str
    """Short id for ``--list`` and the URL, e.g. ``"quadrants"``."""
    title: str
    text: str
    """Markdown, cited to the paper."""
    build: ViewBuilder = field(repr=False)

    def view(self, demo: DemoBatch, *, upper: float, lower: float, iteration: int | None = None) -> PlaneView:
        """What the lesson shows under the learner's bounds, at ``iteration`` (None: the lesson's default).

        Raises:
            SettingsError: a bound of the wrong sign (u_b <= 0 or l_b >= 0), as :meth:`Settings.validate` words it.
            ValueError: an iteration outside the lesson's ``iteration_range``.
        """
        demo.learner_settings(upper=upper, lower=lower)
        return self.build(demo, upper, lower, iteration)


def pick_iteration(key: str, iteration: int | None, first: int, last: int, default: int) -> int:
    if iteration is None:
        return default
    if not first <= iteration <= last:
        where = f"iteration {first} only" if first == last else f"iterations {first}..{last}"
        raise ValueError(f"lesson {key!r} shows {where}, got iteration {iteration}")
    return iteration


def make_view(
    demo: DemoBatch,
    log_ratio: np.ndarray,
    rule: ClipRule,
    upper: float,
    lower: float,
    iteration: int,
    iteration_range: tuple[int, int],
    caption: str,
    *,
    faint_rule: ClipRule | None = None,
    shade_clip_regions: bool = True,
    curves: dict[str, np.ndarray] | None = None,
    marks: dict[str, float] | None = None,
    disagree: np.ndarray | None = None,
) -> PlaneView:
    upper_line, lower_line = rule.thresholds(Settings(upper=upper, lower=lower, clip_ratio=demo.clip_ratio))
    classes = classify_points(demo.advantages, log_ratio, upper_line=upper_line, lower_line=lower_line)
    classes.flags.writeable = False
    return PlaneView(
        advantages=demo.advantages,
        log_ratio=log_ratio,
        classes=classes,
        rule=rule,
        upper=upper,
        lower=lower,
        clip_ratio=demo.clip_ratio,
        faint_rule=faint_rule,
        shade_clip_regions=shade_clip_regions and rule is not NO_CLIP,
        iteration=iteration,
        iteration_range=iteration_range,
        counts=demo.counts(log_ratio, upper=upper, lower=lower),
        curves=curves or {},
        marks=marks or {},
        caption=caption,
        disagree=disagree,
    )


def clipped_masks(
    advantages: np.ndarray, log_ratio: np.ndarray, rule: ClipRule, *, upper: float, lower: float, clip_ratio: float
) -> np.ndarray:
    """``[..., N]`` bool: the samples a rule clips (zero gradient): ``A >= 0`` above its upper line, ``A < 0`` below its lower line.

    ``log_ratio`` may be one snapshot ``[N]`` or a run ``[K + 1, N]``.
    """
    upper_line, lower_line = rule.thresholds(Settings(upper=upper, lower=lower, clip_ratio=clip_ratio))
    right = advantages >= 0
    return (right & (log_ratio > upper_line)) | (~right & (log_ratio < lower_line))


def first_above(values: np.ndarray, threshold: float, *, before: int) -> int | None:
    """The first index ``< before`` whose value exceeds ``threshold``: where Algorithm 1 would stop."""
    above = np.flatnonzero(values[:before] > threshold)
    return int(above[0]) if above.size else None
