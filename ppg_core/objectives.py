"""The paper's objectives and the diagnostics of the advantage-policy plane, as pure functions.

Every function here is a plain function of tensors (or numpy arrays): no state, no I/O, no
logging. Shapes are given as ``[N]`` (one value per roll-out sample) and ``[N, act_dim]``.

Notation (the paper, Section "PPG"): ``d = log pi_theta(a|s) - log pi_old(a|s)`` is the
log-probability ratio, ``r = exp(d)`` the probability ratio, ``A`` the normalised GAE
advantage (A-hat). All objectives are to be *maximised*.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal, get_args

import numpy as np
import torch

Algorithm = Literal["ppg", "ppo", "vpg", "ppg-nclip"]
"""The four objectives: PPG (Eq. Loss_PPG), PPO (Eq. Loss_PPO), VPG (Eq. Loss_VPG), and PPG
without clipping (Eq. Loss_PPG_NCLIP, the paper's Fig. 3)."""

ALGORITHMS: Final[tuple[str, ...]] = get_args(Algorithm)

# 0.5 * log(2 * pi * e): the differential entropy of a unit Gaussian, per dimension.
_HALF_LOG_2PI_E: Final[float] = 0.5 * (1.0 + math.log(2.0 * math.pi))
_HALF_LOG_2PI: Final[float] = 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------
# Gaussian policy pieces
# --------------------------------------------------------------------------------------


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over action dimensions.

    Args:
        actions: ``[N, act_dim]`` the sampled actions.
        mean: ``[N, act_dim]`` the policy means.
        log_std: ``[act_dim]`` or ``[N, act_dim]`` the log standard deviations.

    Returns:
        ``[N]`` ``log pi(a|s)``.
    """
    return gaussian_log_prob_of_squares(standardised_actions(actions, mean, log_std).square(), log_std)


def standardised_actions(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``z = (a - mu) / sigma``, ``[N, act_dim]``."""
    return (actions - mean) * torch.exp(-log_std)


def gaussian_log_prob_of_squares(z_squared: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``[N]`` ``log pi(a|s) = sum_j -z_j^2 / 2 - log sigma_j - log(2 pi) / 2``, from ``z^2 [N, act_dim]``.

    The second half of :func:`gaussian_log_prob`, apart so that the policy's hand-written
    backward (:class:`ppg_core.networks.PolicyPass`) can keep ``z``.
    """
    act_dim = z_squared.shape[-1]
    # The z^2 sum as a product with a ones vector: torch's reduction over a short last
    # dimension costs several times a BLAS matrix-vector product, and the policy iterations
    # compute this 81 times an epoch.
    squares = z_squared @ torch.ones(act_dim, dtype=z_squared.dtype)
    return -0.5 * squares - (log_std.sum(dim=-1) + act_dim * _HALF_LOG_2PI)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Differential entropy per action dimension, averaged over dimensions (and samples).

    This is the scale Spinning Up logs and the paper's Table 1 uses: with the initial
    ``log_std = -0.5`` it is ``0.5 * log(2 pi e) - 0.5 = 0.919``.

    Args:
        log_std: ``[act_dim]`` or ``[N, act_dim]``.

    Returns:
        A scalar tensor.
    """
    return (_HALF_LOG_2PI_E + log_std).mean()


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """Analytic ``KL(p || q)`` between diagonal Gaussians, summed over dimensions, averaged over states.

    The paper's exact KL is ``KL(pi_theta || pi_old)``: pass the current policy as ``p``.

    Args:
        mean_p, mean_q: ``[N, act_dim]``.
        log_std_p, log_std_q: ``[act_dim]`` or ``[N, act_dim]``.

    Returns:
        A scalar tensor, ``>= 0``.
    """
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    mean_term = (mean_p - mean_q).square() * torch.exp(-2.0 * log_std_q)
    per_dim = 0.5 * (var_ratio + mean_term - 1.0) - (log_std_p - log_std_q)
    return per_dim.sum(dim=-1).mean()


# --------------------------------------------------------------------------------------
# The objectives
# --------------------------------------------------------------------------------------


def ppo_clip_lines(clip_ratio: float) -> tuple[float, float]:
    """PPO's clip drawn in the advantage-policy plane: ``d = log(1 + eps)`` for ``A > 0`` and
    ``d = log(1 - eps)`` for ``A < 0`` (+0.1823 and -0.2231 for eps = 0.2)."""
    return math.log1p(clip_ratio), math.log1p(-clip_ratio)


def surrogate_terms(
    algo: Algorithm,
    logp: torch.Tensor,
    logp_old: torch.Tensor,
    adv: torch.Tensor,
    *,
    upper: float = 0.2,
    lower: float = -0.2,
    clip_ratio: float = 0.2,
) -> torch.Tensor:
    """Per-sample terms of the objective; their mean is the objective (see :func:`surrogate`).

    Returns:
        ``[N]`` tensor, differentiable in ``logp``.
    """
    if algo == "vpg":
        # Eq. Loss_VPG: the policy-gradient theorem's objective.
        return logp * adv
    d = logp - logp_old
    if algo == "ppg-nclip":
        # Eq. Loss_PPG_NCLIP: gradient identical to VPG's at every theta (logp_old is constant).
        return d * adv
    if algo == "ppg":
        # Eq. Loss_PPG: delta = min(d, u_b) for A >= 0, max(d, l_b) for A < 0. Clipped
        # samples take a constant, so their gradient is exactly zero.
        delta = torch.where(adv >= 0, torch.clamp(d, max=upper), torch.clamp(d, min=lower))
        return adv * delta
    if algo == "ppo":
        # Eq. Loss_PPO: min(r A, clip(r, 1 - eps, 1 + eps) A).
        ratio = torch.exp(d)
        clipped = torch.clamp(ratio, 1.0 - clip_ratio, 1.0 + clip_ratio)
        return torch.minimum(ratio * adv, clipped * adv)
    raise ValueError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}")


def surrogate(
    algo: Algorithm,
    logp: torch.Tensor,
    logp_old: torch.Tensor,
    adv: torch.Tensor,
    *,
    upper: float = 0.2,
    lower: float = -0.2,
    clip_ratio: float = 0.2,
) -> torch.Tensor:
    """The scalar objective to maximise, for one of the four algorithms.

    Args:
        algo: ``"ppg"``, ``"ppo"``, ``"vpg"`` or ``"ppg-nclip"``.
        logp: ``[N]`` ``log pi_theta(a|s)``, differentiable.
        logp_old: ``[N]`` ``log pi_old(a|s)``, constant.
        adv: ``[N]`` normalised advantages A-hat, constant.
        upper: PPG's upper clip bound ``u_b > 0`` (used by ``ppg`` only).
        lower: PPG's lower clip bound ``l_b < 0`` (used by ``ppg`` only).
        clip_ratio: PPO's ``eps`` in ``(0, 1)`` (used by ``ppo`` only).

    Returns:
        A scalar tensor, ``mean`` over the N samples of the per-sample terms.
    """
    terms = surrogate_terms(algo, logp, logp_old, adv, upper=upper, lower=lower, clip_ratio=clip_ratio)
    return terms.mean()


# --------------------------------------------------------------------------------------
# KL estimators, from the plane's y values
# --------------------------------------------------------------------------------------


def kl_k1(log_ratio: torch.Tensor) -> torch.Tensor:
    """``mean(-d)``: Spinning Up's ``approx_kl`` and the paper's early-stop quantity; can be < 0."""
    return (-log_ratio).mean()


def mean_log_ratio(log_ratio: torch.Tensor) -> torch.Tensor:
    """``mean(d)``: the paper's D_MC as printed, the mean y of the plane; equals ``-kl_k1``."""
    return log_ratio.mean()


def kl_k3(log_ratio: torch.Tensor) -> torch.Tensor:
    """``mean((r - 1) - d)``: the non-negative, low-variance estimator of KL(pi_old || pi_theta)."""
    return (torch.expm1(log_ratio) - log_ratio).mean()


# --------------------------------------------------------------------------------------
# The advantage-policy plane
# --------------------------------------------------------------------------------------

ClipRule = Literal["ppg", "ppo", "none"]


def clip_rule_of(algo: Algorithm) -> ClipRule:
    """The clip rule an algorithm applies to its own samples: VPG and PPG-NCLIP clip nothing."""
    return "ppg" if algo == "ppg" else "ppo" if algo == "ppo" else "none"


def clip_thresholds(rule: ClipRule, *, upper: float, lower: float, clip_ratio: float) -> tuple[float, float]:
    """The ``(upper, lower)`` y values of a rule's clip lines; ``(inf, -inf)`` for no clipping."""
    if rule == "ppg":
        return upper, lower
    if rule == "ppo":
        return ppo_clip_lines(clip_ratio)
    return math.inf, -math.inf


class PointClass:
    """Class ids of plane points, mutually exclusive (recording.md's ``plane/points``)."""

    Q1: Final = 1
    Q1_CLIPPED: Final = 2
    Q2: Final = 3
    Q3: Final = 4
    Q3_CLIPPED: Final = 5
    Q4: Final = 6
    AXIS: Final = 7

    NAMES: Final[dict[int, str]] = {
        1: "Q1",
        2: "Q1 clipped",
        3: "Q2",
        4: "Q3",
        5: "Q3 clipped",
        6: "Q4",
        7: "on axis",
    }


def classify_points(adv: np.ndarray, log_ratio: np.ndarray, *, upper_line: float, lower_line: float) -> np.ndarray:
    """The class id of every point ``(A, d)`` of the plane (see :class:`PointClass`).

    Quadrants go counter-clockwise from top right; ``A >= 0`` is the right half plane
    (the paper's ``A-hat >= 0`` branch of delta); ``d == 0`` is "on the axis". A Q1 point is
    clipped above ``upper_line``, a Q3 point below ``lower_line``; Q2 and Q4 never are.

    Args:
        adv: ``[N]`` advantages. log_ratio: ``[N]`` d values.
        upper_line, lower_line: the rule's clip lines (:func:`clip_thresholds`).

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
        """``(upper, lower)`` clipped counts under a rule; ``(0, 0)`` for no clipping."""
        if rule == "ppg":
            return self.ppg_clip_upper, self.ppg_clip_lower
        if rule == "ppo":
            return self.ppo_clip_upper, self.ppo_clip_lower
        return 0, 0


def plane_counts(
    adv: torch.Tensor | np.ndarray,
    log_ratio: torch.Tensor | np.ndarray,
    *,
    upper: float,
    lower: float,
    clip_ratio: float,
) -> PlaneCounts:
    """Count the plane's points by quadrant, and the clipped ones under both PPG's and PPO's rule.

    Counted in numpy on the host (one copy of two ``[N]`` vectors): the counting runs every
    snapshot, 80 times an epoch, and numpy's small-array operations cost a third of torch's.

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


def _host(values: torch.Tensor | np.ndarray) -> np.ndarray:
    return values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
