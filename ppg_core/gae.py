"""Generalised advantage estimation and rewards-to-go (Algorithm 1, lines 5-6), pure numpy.

Terminations and truncations differ (SB3 issue 633): a time-limit truncation, or the cut at
the end of an epoch's roll-out, bootstraps with ``V(s_{t+1})``; a true termination does not.
The caller encodes that in ``next_values``: ``V(s_{t+1})`` where the episode goes on or was
cut, ``0`` where it terminated.
"""

from __future__ import annotations

import numpy as np


def gae_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    segment_ends: np.ndarray,
    *,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(gamma, lambda) advantages and discounted rewards-to-go, for ``E`` parallel envs.

    Args:
        rewards: ``[T, E]`` r_t.
        values: ``[T, E]`` V(s_t).
        next_values: ``[T, E]`` the bootstrap value of s_{t+1}: V(s_{t+1}) if the episode goes
            on or was truncated or cut at the roll-out's end; 0 if it terminated at t.
        segment_ends: ``[T, E]`` bool, True where the trajectory segment ends at t (episode
            terminated or truncated). The last row is always treated as an end (the cut).
        gamma: discount factor.
        gae_lambda: GAE's lambda.

    Returns:
        ``(advantages, returns)``, each ``[T, E]`` float64. ``returns`` is Spinning Up's
        reward-to-go: the discounted sum of rewards to the segment end plus the discounted
        bootstrap value there; it is the value function's regression target.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    returns = np.zeros_like(rewards)
    deltas = rewards + gamma * next_values - values  # the TD residuals of GAE's Eq. (10)
    ends = np.asarray(segment_ends, dtype=bool).copy()
    ends[-1] = True
    running_advantage = np.zeros(rewards.shape[1:])
    running_return = np.zeros(rewards.shape[1:])
    for t in range(steps - 1, -1, -1):
        keep = ~ends[t]
        running_advantage = deltas[t] + gamma * gae_lambda * np.where(keep, running_advantage, 0.0)
        running_return = rewards[t] + gamma * np.where(keep, running_return, next_values[t])
        advantages[t] = running_advantage
        returns[t] = running_return
    return advantages, returns


def normalise(advantages: np.ndarray) -> np.ndarray:
    """A-hat: mean 0 and (population) std 1 over the whole roll-out, as Spinning Up does."""
    std = advantages.std()
    return (advantages - advantages.mean()) / (std if std > 0 else 1.0)
