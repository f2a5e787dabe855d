"""One epoch's training batch from its roll-out (Algorithm 1, lines 5-6): the values, the
bootstrapped next values, GAE advantages (normalised) and rewards-to-go. pi_old's
log-probabilities are not here: the policy iterations evaluate them at iteration 0
(:func:`ppg_core.policy_update.policy_iterations`).

Samples are flattened time-major: sample ``t * E + e`` is step ``t`` of env ``e``. The
advantage math itself is in :mod:`ppg_core.gae`; see docs/algorithms.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ppg_core.gae import gae_advantages, normalise
from ppg_core.networks import ValueFunction
from ppg_core.policy_update import PolicyBatch
from ppg_core.records import EpochBatch, frozen_array
from ppg_core.rollout import NonFiniteError, Rollout


@dataclass(frozen=True)
class TrainingBatch:
    """One epoch's training tensors, flattened time-major (index t * E + e)."""

    policy: PolicyBatch
    """What the policy iterations (lines 7-13) take."""
    returns: torch.Tensor
    """``[N]`` float32 rewards-to-go, the value fit's target (line 15)."""
    values: np.ndarray
    """``[N]`` float64 V(s_t) before the value fit."""
    plane: EpochBatch
    """The per-sample data every iteration record of this epoch shares."""

    @property
    def observations(self) -> torch.Tensor:
        return self.policy.observations


def next_state_values(
    values: np.ndarray,
    bootstrap: np.ndarray,
    *,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> np.ndarray:
    """``V(s_{t+1})`` for every step, as :func:`ppg_core.gae.gae_advantages` wants it.

    Args:
        values: ``[T, E]`` V(s_t).
        bootstrap: ``[ended + E]`` V of the final observation of every episode that ended
            (in ``terminated | truncated`` row-major order), then V(s_T) of each env at the
            roll-out's cut.
        terminated, truncated: ``[T, E]`` bool.

    Returns:
        ``[T, E]``: the next step's value where the episode goes on, V(final observation)
        where the time limit truncated it, V(s_T) at the cut, and 0 where it terminated
        (a true termination has no future; SB3 issue 633).
    """
    ended = terminated | truncated
    ended_count = int(ended.sum())
    next_values = np.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = bootstrap[ended_count:]
    next_values[ended] = bootstrap[:ended_count]
    next_values[terminated] = 0.0
    return next_values


def prepare_batch(
    rollout: Rollout,
    value: ValueFunction,
    *,
    epoch: int,
    gamma: float,
    gae_lambda: float,
) -> TrainingBatch:
    """Lines 5-6 for one roll-out of ``T`` steps of ``E`` envs.

    Raises:
        NonFiniteError: the advantages overflowed (NaN or inf rewards or values).
    """
    steps, num_envs = rollout.rewards.shape
    with torch.no_grad():
        observations = torch.from_numpy(rollout.observations.reshape(steps * num_envs, -1))
        values = value(observations).numpy().astype(np.float64).reshape(steps, num_envs)
        ended = rollout.terminated | rollout.truncated
        bootstrap_observations = np.concatenate([rollout.final_observations[ended], rollout.last_observations])
        bootstrap = value(torch.from_numpy(bootstrap_observations)).numpy().astype(np.float64)
    next_values = next_state_values(values, bootstrap, terminated=rollout.terminated, truncated=rollout.truncated)
    advantages, returns = gae_advantages(
        rollout.rewards, values, next_values, ended, gamma=gamma, gae_lambda=gae_lambda
    )
    flat_advantages = normalise(advantages.reshape(-1))
    if not np.isfinite(flat_advantages).all():
        raise NonFiniteError("advantages are NaN or inf (rewards or values overflowed)")
    actions = torch.from_numpy(rollout.actions.reshape(steps * num_envs, -1))
    advantages32 = flat_advantages.astype(np.float32)
    plane = EpochBatch(
        epoch=epoch,
        advantages=frozen_array(advantages32.copy()),
        env_index=frozen_array(np.tile(np.arange(num_envs, dtype=np.int32), steps)),
        step_index=frozen_array(np.repeat(np.arange(steps, dtype=np.int32), num_envs)),
        episode_index=frozen_array(rollout.episode_index.reshape(-1)),
    )
    policy_batch = PolicyBatch(
        observations=observations,
        actions=actions,
        advantages=torch.from_numpy(advantages32),
    )
    return TrainingBatch(
        policy=policy_batch,
        returns=torch.from_numpy(returns.reshape(-1).astype(np.float32)),
        values=values.reshape(-1),
        plane=plane,
    )


def explained_variance(predicted: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - predicted) / Var(target); NaN when the target is constant."""
    variance = float(np.var(target))
    return float("nan") if variance == 0 else 1.0 - float(np.var(target - predicted)) / variance
