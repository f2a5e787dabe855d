"""The per-snapshot diagnostics of the advantage-policy plane (algorithms.md, "Diagnostics").

Computed from tensors the policy iteration already has (one forward pass serves both the
loss and its snapshot), with a single host sync per snapshot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ppg_core.objectives import (
    PlaneCounts,
    gaussian_entropy,
    gaussian_kl,
    kl_k1,
    kl_k3,
    mean_log_ratio,
    plane_counts,
)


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


def plane_statistics(
    *,
    adv: torch.Tensor,
    log_ratio: torch.Tensor,
    terms: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    mean_old: torch.Tensor,
    log_std_old: torch.Tensor,
    upper: float,
    lower: float,
    clip_ratio: float,
) -> PlaneStatistics:
    """Diagnostics of one snapshot.

    Args:
        adv: ``[N]`` A-hat. log_ratio: ``[N]`` d. terms: ``[N]`` the objective's per-sample
            terms (:func:`ppg_core.objectives.surrogate_terms`).
        mean, mean_old: ``[N, act_dim]``; log_std, log_std_old: ``[act_dim]``.
        upper, lower, clip_ratio: the bounds in force, for the clip counts of both rules.
    """
    with torch.no_grad():
        count = adv.shape[0]
        right = adv >= 0
        mean_gap = (mean - mean_old).square().mean(dim=0) if log_std.dim() == 1 else None
        scalars = torch.stack(
            [
                (terms * right).sum() / count,
                (terms * ~right).sum() / count,
                kl_k1(log_ratio),
                mean_log_ratio(log_ratio),
                kl_k3(log_ratio),
            ]
        )
        # One host sync for the snapshot: the scalars and the [act_dim] vectors the KL needs.
        objective_pos, objective_neg, k1, mean_d, k3 = scalars.tolist()
        if mean_gap is not None:
            exact, exact_reverse = _kl_both_ways(
                mean_gap.cpu().numpy(), log_std.cpu().numpy(), log_std_old.cpu().numpy()
            )
        else:  # a state-dependent std: the general form, per state
            exact = gaussian_kl(mean, log_std, mean_old, log_std_old).item()
            exact_reverse = gaussian_kl(mean_old, log_std_old, mean, log_std).item()
        entropy = gaussian_entropy(log_std).item()
    return PlaneStatistics(
        counts=plane_counts(adv, log_ratio, upper=upper, lower=lower, clip_ratio=clip_ratio),
        objective_pos=objective_pos,
        objective_neg=objective_neg,
        objective=objective_pos + objective_neg,
        kl_k1=k1,
        mean_d=mean_d,
        kl_k3=k3,
        kl_exact=exact,
        kl_exact_reverse=exact_reverse,
        entropy=entropy,
    )


def _kl_both_ways(mean_gap: np.ndarray, log_std: np.ndarray, log_std_old: np.ndarray) -> tuple[float, float]:
    """``KL(pi || pi_old)`` and ``KL(pi_old || pi)``, averaged over states, for a state-independent log std.

    With the paper's policy (log std a parameter, not a function of the state) the squared
    mean gap can be averaged over states first (``mean_gap [act_dim]``), so both directions
    cost one ``[N, act_dim]`` pass; it is the sum of :func:`ppg_core.objectives.gaussian_kl`,
    reordered, done in float64 on ``act_dim`` numbers.
    """
    mean_gap, log_std, log_std_old = (np.asarray(value, dtype=np.float64) for value in (mean_gap, log_std, log_std_old))
    log_gap = log_std - log_std_old
    forward = 0.5 * (np.exp(2.0 * log_gap) + mean_gap * np.exp(-2.0 * log_std_old) - 1.0) - log_gap
    reverse = 0.5 * (np.exp(-2.0 * log_gap) + mean_gap * np.exp(-2.0 * log_std) - 1.0) + log_gap
    return float(forward.sum()), float(reverse.sum())
