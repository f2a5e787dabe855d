"""The policy iterations of one epoch (Algorithm 1, lines 7-13), shared by the trainer and the what-if lab.

The same function runs a live epoch and re-runs a saved one, so a re-run with the run's own
settings reproduces the recorded snapshots (exactly on the machine that ran it, to float
rounding on another). pi_old's log-probabilities, means and std are taken from the first
iteration's own forward pass, where theta = theta_old (line 3): d is exactly 0 at
iteration 0 on every machine, whatever another machine stored.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ppg_core.algorithms import Algorithm
from ppg_core.diagnostics import PlaneStatistics, PolicyAt, plane_statistics
from ppg_core.gaussian import gaussian_log_prob
from ppg_core.networks import GaussianPolicy
from ppg_core.rollout import NonFiniteError
from ppg_core.settings import Settings


@dataclass(frozen=True)
class PolicyBatch:
    """What the policy iterations need of a roll-out (tensors, flattened samples).

    It holds no pi_old: the policy handed to :func:`policy_iterations` is at theta_old, and
    its first forward pass is pi_old, evaluated on the machine that runs the iterations.
    """

    observations: torch.Tensor
    """``[N, obs_dim]``"""
    actions: torch.Tensor
    """``[N, act_dim]``"""
    advantages: torch.Tensor
    """``[N]`` A-hat."""


@dataclass(frozen=True)
class Snapshot:
    """One snapshot of the plane, before a step or after the last one."""

    iteration: int
    log_ratio: torch.Tensor
    """``[N]`` d, detached."""
    stats: PlaneStatistics
    early_stop: bool
    final: bool


@dataclass(frozen=True)
class PolicyUpdate:
    steps: int
    """Policy steps taken (n if no early stop)."""
    early_stopped: bool
    first: PlaneStatistics
    last: PlaneStatistics


def _ignore(_: Snapshot) -> None:
    pass


def _nothing() -> None:
    pass


def policy_iterations(
    policy: GaussianPolicy,
    optimizer: torch.optim.Optimizer,
    batch: PolicyBatch,
    *,
    algo: Algorithm,
    settings: Settings,
    on_snapshot: Callable[[Snapshot], None] = _ignore,
    between_iterations: Callable[[], object] = _nothing,
) -> PolicyUpdate:
    """Up to ``settings.max_iterations`` steps of gradient ascent, a snapshot before each and one after the last.

    ``policy`` must be at theta_old (Algorithm 1, line 3: pi_old <- pi before the roll-out):
    iteration 0's forward pass defines pi_old's log-probabilities, means and std, so d is
    exactly 0 there by construction, not by two computations happening to round alike.

    Before each step, the early stop (lines 9-11) ends the loop once k1 = mean(-d) exceeds
    ``settings.target_kl`` (never for an algorithm that does not stop early, never when the
    target is None).

    Raises:
        NonFiniteError: the objective became NaN or inf.
    """
    iterations = settings.max_iterations
    target_kl = settings.target_kl if algo.stops_early else None
    first: PlaneStatistics | None = None
    logp_old: torch.Tensor | None = None
    policy_old: PolicyAt | None = None
    for iteration in range(iterations + 1):
        mean, log_std = policy(batch.observations)
        logp = gaussian_log_prob(batch.actions, mean, log_std)
        if logp_old is None or policy_old is None:  # iteration 0, theta = theta_old: this pass is pi_old
            logp_old = logp.detach()
            policy_old = PolicyAt(mean.detach(), log_std.detach().clone())
        terms = algo.terms(logp, logp_old, batch.advantages, settings)
        log_ratio = (logp - logp_old).detach()
        stats = plane_statistics(
            advantages=batch.advantages,
            log_ratio=log_ratio,
            terms=terms,
            policy=PolicyAt(mean.detach(), log_std.detach()),
            policy_old=policy_old,
            settings=settings,
        )
        if not math.isfinite(stats.objective):  # the float64 sum of the same terms
            raise NonFiniteError(f"the policy objective is {stats.objective} at policy iteration {iteration}")
        first = first or stats
        early = target_kl is not None and iteration < iterations and stats.kl_k1 > target_kl
        final = early or iteration == iterations
        on_snapshot(Snapshot(iteration, log_ratio, stats, early, final))
        if final:
            return PolicyUpdate(iteration, early, first, stats)
        # The boundary between iterations: a paused run shows this snapshot and waits here.
        between_iterations()
        # Line 13: a step of gradient ascent on the objective (descent on its negative).
        optimizer.zero_grad(set_to_none=True)
        (-terms.mean()).backward()
        optimizer.step()
    raise AssertionError("unreachable: the last iteration always returns")


def as_numpy(log_ratio: torch.Tensor) -> np.ndarray:
    """A read-only float32 copy of d for a record."""
    array = log_ratio.numpy().copy()
    array.flags.writeable = False
    return array
