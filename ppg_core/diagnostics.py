"""The per-snapshot diagnostics of the advantage-policy plane (docs/algorithms.md, "Diagnostics of every snapshot").

Computed from tensors the policy iteration already has (one forward pass serves both the
objective and its snapshot), each statistic by its one function in :mod:`ppg_core.plane` or :mod:`ppg_core.gaussian`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ppg_core.gaussian import gaussian_entropy, gaussian_kl
from ppg_core.plane import PlaneCounts, kl_k1, kl_k3, objective_split, plane_counts
from ppg_core.settings import Settings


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
class PolicyAt:
    """A policy's outputs on the roll-out states: ``mean [N, act_dim]``, ``log_std [act_dim]`` (or ``[N, act_dim]``)."""

    mean: torch.Tensor
    log_std: torch.Tensor


@torch.no_grad()
def plane_statistics(
    *,
    advantages: torch.Tensor,
    log_ratio: torch.Tensor,
    terms: torch.Tensor,
    policy: PolicyAt,
    policy_old: PolicyAt,
    settings: Settings,
) -> PlaneStatistics:
    """Diagnostics of one snapshot.

    Args:
        advantages: ``[N]`` A. log_ratio: ``[N]`` d. terms: ``[N]`` the objective's per-sample
            terms (``Algorithm.terms`` of :mod:`ppg_core.algorithms`).
        policy, policy_old: pi_theta and pi_old on the roll-out states.
        settings: the bounds in force, for the clip counts of both rules.
    """
    return snapshot_statistics(
        advantages=advantages,
        log_ratio=log_ratio,
        terms=terms,
        settings=settings,
        kl_exact=gaussian_kl(policy.mean, policy.log_std, policy_old.mean, policy_old.log_std).item(),
        kl_exact_reverse=gaussian_kl(policy_old.mean, policy_old.log_std, policy.mean, policy.log_std).item(),
        entropy=gaussian_entropy(policy.log_std.double()).item(),
    )


@torch.no_grad()
def snapshot_statistics(
    *,
    advantages: torch.Tensor,
    log_ratio: torch.Tensor,
    terms: torch.Tensor,
    settings: Settings,
    kl_exact: float,
    kl_exact_reverse: float,
    entropy: float,
) -> PlaneStatistics:
    """A snapshot's counts, objective split and KL estimators, with the exact KL and the entropy
    given: :func:`plane_statistics` computes them for ppg-viz's Gaussian policy, a library's
    run (:mod:`ppg_viz.api`) from its own distributions."""
    d = log_ratio.double()  # the KL estimators in float64: k1 decides the early stop
    objective_pos, objective_neg = objective_split(terms, advantages)
    k1 = kl_k1(d).item()
    return PlaneStatistics(
        counts=plane_counts(
            advantages, log_ratio, upper=settings.upper, lower=settings.lower, clip_ratio=settings.clip_ratio
        ),
        objective_pos=objective_pos,
        objective_neg=objective_neg,
        objective=objective_pos + objective_neg,
        kl_k1=k1,
        mean_d=-k1,
        kl_k3=kl_k3(d).item(),
        kl_exact=kl_exact,
        kl_exact_reverse=kl_exact_reverse,
        entropy=entropy,
    )
