"""The advantage-policy plane: its clip lines and rules, point classes, counts, KL estimators and objective split.

Every function here is a plain function of tensors (or numpy arrays): no state, no I/O, no
logging. Shapes are given as ``[N]`` (one value per roll-out sample). The algorithms'
objectives are in :mod:`ppg_core.algorithms`, the Gaussian's log-density, entropy and KL in
:mod:`ppg_core.gaussian`, a snapshot's statistics in :mod:`ppg_core.diagnostics`; the math is
in docs/algorithms.md.

Notation (the paper, Section "PPG"): ``d = log pi_theta(a|s) - log pi_old(a|s)`` is the
log-probability ratio, ``r = exp(d)`` the probability ratio, ``A`` the normalised GAE
advantage (A-hat).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import torch

from ppg_core.settings import Settings


def ppo_clip_lines(clip_ratio: float) -> tuple[float, float]:
    """PPO's clip drawn in the advantage-policy plane: ``d = log(1 + eps)`` for ``A > 0`` and
    ``d = log(1 - eps)`` for ``A < 0`` (+0.1823 and -0.2231 for eps = 0.2)."""
    return math.log1p(clip_ratio), math.log1p(-clip_ratio)


def kl_k1(log_ratio: torch.Tensor) -> torch.Tensor:
    """``mean(-d)``: Spinning Up's ``approx_kl`` and the paper's early-stop quantity; can be < 0."""
    return (-log_ratio).mean()


def kl_k3(log_ratio: torch.Tensor) -> torch.Tensor:
    """``mean((r - 1) - d)``: the non-negative, low-variance estimator of KL(pi_old || pi_theta)."""
    return (torch.expm1(log_ratio) - log_ratio).mean()


class PointClass:
    """Class ids of plane points, mutually exclusive (docs/recording.md's ``plane/points``)."""

    Q1: Final = 1
    Q1_CLIPPED: Final = 2
    Q2: Final = 3
    Q3: Final = 4
    Q3_CLIPPED: Final = 5
    Q4: Final = 6
    AXIS: Final = 7
    Q2_CLIPPED: Final = 8
    """A < 0, d above a two-sided clip's line (INTELLECT-2's delta in TRL): never from
    :func:`classify_points`, only from a producer whose loss has such a clip."""

    NAMES: Final[dict[int, str]] = {
        1: "Q1",
        2: "Q1 clipped",
        3: "Q2",
        4: "Q3",
        5: "Q3 clipped",
        6: "Q4",
        7: "on axis",
        8: "Q2 clipped",
    }
    OF_A_RULE: Final[tuple[int, ...]] = (1, 2, 3, 4, 5, 6, 7)
    """The classes :func:`classify_points` gives under a rule's two lines (all but ``Q2_CLIPPED``)."""


def classify_points(adv: np.ndarray, log_ratio: np.ndarray, *, upper_line: float, lower_line: float) -> np.ndarray:
    """The class id of every point ``(A, d)`` of the plane (see :class:`PointClass`).

    Quadrants go counter-clockwise from top right; ``A >= 0`` is the right half plane
    (the paper's ``A-hat >= 0`` branch of delta); ``d == 0`` is "on the axis". A Q1 point is
    clipped above ``upper_line``, a Q3 point below ``lower_line``; Q2 and Q4 never are.

    Args:
        adv: ``[N]`` advantages. log_ratio: ``[N]`` d values.
        upper_line, lower_line: the rule's clip lines (:attr:`ClipRule.thresholds`).

    Returns:
        ``[N]`` uint8 class ids.
    """
    right = adv >= 0
    up = log_ratio > 0
    down = log_ratio < 0
    classes = np.full(adv.shape, PointClass.AXIS, dtype=np.uint8)
    classes[right & up] = PointClass.Q1
    classes[right & (log_ratio > upper_line)] = PointClass.Q1_CLIPPED
    classes[~right & up] = PointClass.Q2
    classes[~right & down] = PointClass.Q3
    classes[~right & (log_ratio < lower_line)] = PointClass.Q3_CLIPPED
    classes[right & down] = PointClass.Q4
    return classes


@dataclass(frozen=True)
class PlaneCounts:
    """Quadrant and clip counts of one snapshot. ``q1 + q2 + q3 + q4 + axis == N``."""

    q1: int
    q2: int
    q3: int
    q4: int
    axis: int
    ppg_clip_upper: int
    """Points PPG's rule clips above u_b (``A >= 0, d > u_b``)."""
    ppg_clip_lower: int
    """Points PPG's rule clips below l_b (``A < 0, d < l_b``)."""
    ppo_clip_upper: int
    """Points PPO's rule clips (``A >= 0, d > log(1 + eps)``)."""
    ppo_clip_lower: int
    """Points PPO's rule clips (``A < 0, d < log(1 - eps)``)."""

    @property
    def total(self) -> int:
        return self.q1 + self.q2 + self.q3 + self.q4 + self.axis

    def clipped(self, rule: ClipRule) -> tuple[int, int]:
        """``(upper, lower)`` clipped counts under a rule (:class:`ClipRule`); ``(0, 0)`` for none."""
        return rule.counted(self)


def even_subsample(count: int, limit: int) -> np.ndarray | None:
    """``[limit]`` indexes spread evenly over ``range(count)`` (first and last kept), so a
    subsample keeps the cloud's shape; None when ``count <= limit`` (keep every point)."""
    if count <= limit:
        return None
    return np.linspace(0, count - 1, limit).round().astype(np.int64)


def plane_counts(
    adv: torch.Tensor | np.ndarray,
    log_ratio: torch.Tensor | np.ndarray,
    *,
    upper: float,
    lower: float,
    clip_ratio: float,
) -> PlaneCounts:
    """Count the plane's points by quadrant, and the clipped ones under both PPG's and PPO's rule.

    Counted in numpy on the host (one copy of two ``[N]`` vectors), so that the viewers can
    count their numpy clouds with the same function.

    Args:
        adv, log_ratio: ``[N]`` tensors or arrays.
    """
    adv, log_ratio = _host(adv), _host(log_ratio)
    right = adv >= 0
    up, down = log_ratio > 0, log_ratio < 0
    # Quadrants from four counts: Q2 = (d > 0) - Q1, Q3 = (d < 0) - Q4, the rest on the axis.
    ups, downs = np.count_nonzero(up), np.count_nonzero(down)
    q1, q4 = np.count_nonzero(up & right), np.count_nonzero(down & right)
    ppo_upper, ppo_lower = ppo_clip_lines(clip_ratio)
    right_d = np.where(right, log_ratio, -np.inf)  # d of A >= 0 samples, -inf elsewhere
    left_d = np.where(right, np.inf, log_ratio)  # d of A < 0 samples, +inf elsewhere
    return PlaneCounts(
        q1=int(q1),  # A >= 0, d > 0
        q2=int(ups - q1),  # A < 0, d > 0
        q3=int(downs - q4),  # A < 0, d < 0
        q4=int(q4),  # A >= 0, d < 0
        axis=int(adv.shape[0] - ups - downs),  # d == 0 (or NaN, which the loop refuses first)
        ppg_clip_upper=int(np.count_nonzero(right_d > upper)),
        ppg_clip_lower=int(np.count_nonzero(left_d < lower)),
        ppo_clip_upper=int(np.count_nonzero(right_d > ppo_upper)),
        ppo_clip_lower=int(np.count_nonzero(left_d < ppo_lower)),
    )


def objective_split(terms: torch.Tensor, adv: torch.Tensor) -> tuple[float, float]:
    """Fig. 1's split of the objective: ``(sum over A >= 0, sum over A < 0)`` of the ``[N]`` terms, each / N.

    Summed in float64, so the two halves add up to the objective to float64 rounding.
    """
    terms64 = terms.detach().double()
    right = adv >= 0
    count = terms64.shape[0]
    return float(terms64[right].sum()) / count, float(terms64[~right].sum()) / count


def _host(values: torch.Tensor | np.ndarray) -> np.ndarray:
    return values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)


@dataclass(frozen=True)
class ClipRule:
    """The lines beyond which an algorithm's samples get zero gradient, and their counts.

    Points with ``A >= 0`` above the upper line and points with ``A < 0`` below the lower line
    are clipped; Q2 and Q4 never are.
    """

    name: str
    """For display and for recordings: ``ppg``, ``ppo`` or ``none``."""
    thresholds: Callable[[Settings], tuple[float, float]]
    """``settings -> (upper, lower)`` d values of the lines; ``(inf, -inf)`` for no clipping."""
    counted: Callable[[PlaneCounts], tuple[int, int]]
    """``counts -> (upper, lower)`` clipped counts of a snapshot."""


PPG_CLIP = ClipRule(
    "ppg",
    thresholds=lambda settings: (settings.upper, settings.lower),  # d = u_b and d = l_b
    counted=lambda counts: (counts.ppg_clip_upper, counts.ppg_clip_lower),
)
PPO_CLIP = ClipRule(
    "ppo",
    thresholds=lambda settings: ppo_clip_lines(settings.clip_ratio),  # d = log(1 + eps) and d = log(1 - eps)
    counted=lambda counts: (counts.ppo_clip_upper, counts.ppo_clip_lower),
)
NO_CLIP = ClipRule("none", thresholds=lambda settings: (math.inf, -math.inf), counted=lambda counts: (0, 0))
RATIO_CLIP = ClipRule(
    "ratio",
    thresholds=lambda settings: (settings.upper, settings.lower),  # d = log(1 + eps_high) and d = log(1 - eps_low)
    counted=lambda counts: (counts.ppo_clip_upper, counts.ppo_clip_lower),
)
"""PPO's ratio clip with a bound of its own on each side, as TRL's GRPO applies it (DAPO's
clip-higher: ``epsilon``, ``epsilon_high``): a Q1 point (A > 0) is clipped above
``d = log(1 + eps_high)``, a Q3 point below ``d = log(1 - eps_low)``. A run under it records
the two lines in d as ``Settings.upper`` and ``Settings.lower``, and its producer counts the
points its loss clips itself (``PlaneCounts.ppo_clip_*``: the run's one PPO clip; its ppg
fields hold the same, the rule having one pair of lines; tests/test_trl.py pins them to TRL's log)."""
CLIP_RULES: Mapping[str, ClipRule] = {rule.name: rule for rule in (PPG_CLIP, PPO_CLIP, NO_CLIP, RATIO_CLIP)}
"""By name, for reading a recording's rule back."""
