"""The policy iterations of one epoch (Algorithm 1, lines 7-13), shared by the trainer and the what-if lab.

The same function runs a live epoch and re-runs a saved one, so a re-run with the run's own
settings reproduces the recorded snapshots exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ppg_core.diagnostics import EpochConstants, PlaneStatistics, plane_statistics
from ppg_core.networks import GaussianPolicy, PolicyPass
from ppg_core.objectives import Algorithm, surrogate_terms
from ppg_core.records import Settings
from ppg_core.rollout import NonFiniteError


@dataclass(frozen=True)
class PolicyBatch:
    """What the policy iterations need of a roll-out (tensors, flattened samples)."""

    observations: torch.Tensor
    """``[N, obs_dim]``"""
    actions: torch.Tensor
    """``[N, act_dim]``"""
    advantages: torch.Tensor
    """``[N]`` A-hat."""
    logp_old: torch.Tensor
    """``[N]`` log pi_old(a|s)."""
    mean_old: torch.Tensor | None = None
    """``[N, act_dim]`` the means under theta_old; None: the policy is still at theta_old, so
    the first iteration's forward pass gives them (one forward pass fewer)."""
    log_std_old: torch.Tensor | None = None
    """``[act_dim]``; None as for ``mean_old``."""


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
    between_iterations: Callable[[], None] = _nothing,
) -> PolicyUpdate:
    """Up to ``settings.max_iterations`` steps of gradient ascent, a snapshot before each and one after the last.

    Before each step, the early stop (lines 9-11) ends the loop once k1 = mean(-d) exceeds
    ``settings.target_kl`` (never for VPG, never when the target is None).

    Raises:
        NonFiniteError: the objective became NaN or inf.
    """
    iterations = settings.max_iterations
    uses_early_stop = algo != "vpg" and settings.target_kl is not None
    first: PlaneStatistics | None = None
    constants: EpochConstants | None = None
    if batch.mean_old is not None and batch.log_std_old is not None:
        constants = EpochConstants.of(batch.advantages, batch.mean_old, batch.log_std_old)
    for iteration in range(iterations + 1):
        forward = policy.log_prob_pass(batch.observations, batch.actions)
        if constants is None:  # iteration 0 at theta_old: these are pi_old's
            constants = EpochConstants.of(batch.advantages, forward.mean, forward.log_std)
        # The objective is where the algorithms differ: autograd differentiates it with
        # respect to log pi (a graph over [N] vectors); the policy pass does the rest.
        logp = forward.logp.detach().requires_grad_()
        terms = surrogate_terms(
            algo,
            logp,
            batch.logp_old,
            batch.advantages,
            upper=settings.upper,
            lower=settings.lower,
            clip_ratio=settings.clip_ratio,
        )
        log_ratio = forward.logp - batch.logp_old
        stats = plane_statistics(
            constants,
            log_ratio=log_ratio,
            terms=terms.detach(),
            mean=forward.mean,
            log_std=forward.log_std,
            upper=settings.upper,
            lower=settings.lower,
            clip_ratio=settings.clip_ratio,
        )
        if not math.isfinite(stats.objective):  # the float64 sum of the same terms
            raise NonFiniteError(f"the policy objective is {stats.objective} at policy iteration {iteration}")
        first = first or stats
        early = uses_early_stop and iteration < iterations and stats.kl_k1 > settings.target_kl  # type: ignore[operator]
        final = early or iteration == iterations
        on_snapshot(Snapshot(iteration, log_ratio, stats, early, final))
        if final:
            return PolicyUpdate(iteration, early, first, stats)
        # The boundary between iterations: a paused run shows this snapshot and waits here.
        between_iterations()
        # Line 13: a step of gradient ascent on the objective (descent on its negative).
        ascent_step(forward, logp, terms, optimizer)
    raise AssertionError("unreachable: the last iteration always returns")


def ascent_step(forward: PolicyPass, logp: torch.Tensor, terms: torch.Tensor, optimizer: torch.optim.Optimizer) -> None:
    """One optimizer step on ``-mean(terms)``, where ``terms`` are a function of the leaf ``logp``
    (``forward.logp`` with grad), so ``grad = d(-objective)/d logp`` goes back through ``forward``."""
    (grad_logp,) = torch.autograd.grad(-terms.mean(), logp)
    forward.set_gradients(grad_logp)
    optimizer.step()


def as_numpy(log_ratio: torch.Tensor) -> np.ndarray:
    """A read-only float32 copy of d for a record."""
    array = log_ratio.numpy().copy()
    array.flags.writeable = False
    return array
