"""The per-snapshot diagnostics of the advantage-policy plane (algorithms.md, "Diagnostics").

Computed from tensors the policy iteration already has (one forward pass serves both the
loss and its snapshot). The arithmetic runs in numpy on zero-copy views of the CPU
tensors: a snapshot is a few dozen reductions of ``[N]`` vectors, where each torch call
costs its dispatch (about ten microseconds) and numpy's a fraction of that; the lab computes
81 snapshots per re-run. The torch functions of :mod:`ppg_core.objectives` are the
reference the tests compare these with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ppg_core.objectives import PlaneCounts, gaussian_kl, kl_k3, ppo_clip_lines

_HALF_LOG_2PI_E = 0.5 * (1.0 + math.log(2.0 * math.pi))


@dataclass(frozen=True)
class PlaneStatistics:
    """Everything scalar about one snapshot of the plane."""

    counts: PlaneCounts
    objective_pos: float
    """sum over A >= 0 of the objective's per-sample terms, / N (Fig. 1, green)."""
    objective_neg: float
    """sum over A < 0 of the objective's per-sample terms, / N (Fig. 1, blue)."""
    objective: float
    """L = objective_pos + objective_neg (Fig. 1, red)."""
    kl_k1: float
    """mean(-d): Spinning Up's approx_kl, the early-stop quantity; can be negative."""
    mean_d: float
    """mean(d), the paper's D_MC as printed: the mean y of the plane (= -kl_k1)."""
    kl_k3: float
    """mean((r - 1) - d) >= 0."""
    kl_exact: float
    """Mean over roll-out states of the analytic KL(pi_theta || pi_old) (the paper's direction)."""
    kl_exact_reverse: float
    """Mean over roll-out states of the analytic KL(pi_old || pi_theta)."""
    entropy: float
    """Differential entropy per action dimension, averaged over samples and dimensions."""


@dataclass(frozen=True)
class EpochConstants:
    """What every snapshot of one epoch shares: the advantages and pi_old.

    Algorithm 1's policy iterations (lines 7-13) change theta only, so the split of the
    samples into A >= 0 and A < 0, and theta_old's means and log std, are worked out once
    per epoch instead of once per snapshot. Build it with :meth:`of`.
    """

    count: int
    right_index: np.ndarray
    """Indices of the A >= 0 samples (the right half plane)."""
    left_index: np.ndarray
    """Indices of the A < 0 samples."""
    right_weight: np.ndarray
    """``[N]`` float64, 1 where A >= 0: a dot product with it sums the right half."""
    mean_old: np.ndarray
    """``[N, act_dim]`` float32 means under theta_old."""
    log_std_old: np.ndarray
    """``[act_dim]`` (or ``[N, act_dim]``) log std under theta_old."""
    mean_old_tensor: torch.Tensor
    log_std_old_tensor: torch.Tensor

    @classmethod
    def of(cls, adv: torch.Tensor, mean_old: torch.Tensor, log_std_old: torch.Tensor) -> EpochConstants:
        """From ``adv [N]``, ``mean_old [N, act_dim]`` and ``log_std_old [act_dim]`` (copied: the
        caller's policy parameter moves on)."""
        right = _host(adv) >= 0
        log_std_old = log_std_old.detach().clone()
        return cls(
            count=int(right.shape[0]),
            right_index=np.flatnonzero(right),
            left_index=np.flatnonzero(~right),
            right_weight=right.astype(np.float64),
            mean_old=_host(mean_old),
            log_std_old=_host(log_std_old),
            mean_old_tensor=mean_old.detach(),
            log_std_old_tensor=log_std_old,
        )


def plane_statistics(
    constants: EpochConstants,
    *,
    log_ratio: torch.Tensor,
    terms: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    upper: float,
    lower: float,
    clip_ratio: float,
) -> PlaneStatistics:
    """Diagnostics of one snapshot.

    Args:
        constants: the epoch's advantages and pi_old (:meth:`EpochConstants.of`).
        log_ratio: ``[N]`` d. terms: ``[N]`` the objective's per-sample terms
            (:func:`ppg_core.objectives.surrogate_terms`).
        mean: ``[N, act_dim]``; log_std: ``[act_dim]`` (or ``[N, act_dim]``), at theta.
        upper, lower, clip_ratio: the bounds in force, for the clip counts of both rules.
    """
    d = _host(log_ratio)
    count = constants.count
    # Fig. 1's split of L: the terms of the A >= 0 samples (a dot product with the mask) and
    # the rest, summed in float64.
    terms64 = _host(terms).astype(np.float64)
    objective = float(terms64.sum()) / count
    objective_pos = float(terms64 @ constants.right_weight) / count
    k1 = -float(d.sum(dtype=np.float64)) / count  # kl_k1: mean(-d)
    k3 = kl_k3(log_ratio.detach()).item()  # expm1 keeps its precision at tiny d
    log_std_ = _host(log_std)
    if log_std_.ndim == 1:
        gap = _host(mean) - constants.mean_old
        # Mean over states of (mu - mu_old)^2, per action dimension: a ones-vector product
        # is several times faster than numpy's column reduction.
        mean_gap = np.ones(count, dtype=gap.dtype) @ np.square(gap, out=gap) / count
        exact, exact_reverse = _kl_both_ways(mean_gap, log_std_, constants.log_std_old)
    else:  # a state-dependent std: the general form, per state
        with torch.no_grad():
            mean_old, log_std_old = constants.mean_old_tensor, constants.log_std_old_tensor
            exact = gaussian_kl(mean, log_std, mean_old, log_std_old).item()
            exact_reverse = gaussian_kl(mean_old, log_std_old, mean, log_std).item()
    return PlaneStatistics(
        counts=_counts(constants, d, upper=upper, lower=lower, clip_ratio=clip_ratio),
        objective_pos=objective_pos,
        objective_neg=objective - objective_pos,
        objective=objective,
        kl_k1=k1,
        mean_d=-k1,
        kl_k3=k3,
        kl_exact=exact,
        kl_exact_reverse=exact_reverse,
        # gaussian_entropy: per action dimension, averaged over dimensions (and samples).
        entropy=_HALF_LOG_2PI_E + float(np.add.reduce(log_std_, axis=None, dtype=np.float64)) / log_std_.size,
    )


def _counts(constants: EpochConstants, d: np.ndarray, *, upper: float, lower: float, clip_ratio: float) -> PlaneCounts:
    """:func:`ppg_core.objectives.plane_counts`, on the epoch's precomputed halves of the plane:
    each count is one comparison over half of the samples."""
    right, left = d.take(constants.right_index), d.take(constants.left_index)
    ppo_upper, ppo_lower = ppo_clip_lines(clip_ratio)
    q1, q4 = int(np.count_nonzero(right > 0)), int(np.count_nonzero(right < 0))
    q2, q3 = int(np.count_nonzero(left > 0)), int(np.count_nonzero(left < 0))
    return PlaneCounts(
        q1=q1,  # A >= 0, d > 0
        q2=q2,  # A < 0, d > 0
        q3=q3,  # A < 0, d < 0
        q4=q4,  # A >= 0, d < 0
        axis=constants.count - q1 - q2 - q3 - q4,  # d == 0 (or NaN, which the loop refuses first)
        ppg_clip_upper=int(np.count_nonzero(right > upper)),
        ppg_clip_lower=int(np.count_nonzero(left < lower)),
        ppo_clip_upper=int(np.count_nonzero(right > ppo_upper)),
        ppo_clip_lower=int(np.count_nonzero(left < ppo_lower)),
    )


def _host(values: torch.Tensor) -> np.ndarray:
    """A numpy view of a CPU tensor (no copy), detached from autograd."""
    return values.detach().cpu().numpy()


def _kl_both_ways(mean_gap: np.ndarray, log_std: np.ndarray, log_std_old: np.ndarray) -> tuple[float, float]:
    """``KL(pi || pi_old)`` and ``KL(pi_old || pi)``, averaged over states, for a state-independent log std.

    With the paper's policy (log std a parameter, not a function of the state) the squared
    mean gap can be averaged over states first (``mean_gap [act_dim]``), so both directions
    cost one ``[N, act_dim]`` pass; it is the sum of :func:`ppg_core.objectives.gaussian_kl`,
    reordered, done in float64 on ``act_dim`` numbers.
    """
    forward = reverse = 0.0
    # act_dim numbers: plain Python floats (float64) beat numpy's per-call cost here.
    for gap, sigma_log, sigma_log_old in zip(mean_gap.tolist(), log_std.tolist(), log_std_old.tolist(), strict=True):
        log_gap = sigma_log - sigma_log_old
        forward += 0.5 * (math.exp(2.0 * log_gap) + gap * math.exp(-2.0 * sigma_log_old) - 1.0) - log_gap
        reverse += 0.5 * (math.exp(-2.0 * log_gap) + gap * math.exp(-2.0 * sigma_log) - 1.0) + log_gap
    return forward, reverse
