"""Collecting one epoch's roll-out with pi_old (Algorithm 1, line 4).

Episodes go on across epoch boundaries (the cut is bootstrapped with V, as docs/algorithms.md
says), so with several envs no episode is thrown away and every return is a whole episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppg_core.networks import Actor, GaussianPolicy
from ppg_core.vector_env import VectorEnv


class NonFiniteError(RuntimeError):
    """A NaN or inf in an observation, a reward or a loss; the run stops with its last good checkpoint."""


class EpisodeTracker:
    """Running return, length and episode number of every env's current episode.

    Episode numbers are run-wide and deterministic: env ``e``'s ``k``-th episode is
    ``e + E * k``, whatever order the workers answer in.

    Args:
        num_envs: ``E``.
        episodes_started: ``[E]`` episodes each env has begun so far (restored on resume);
            None: one each, the episodes the envs' first reset begins.
        returns, lengths: ``[E]`` return and steps so far of each env's current episode
            (restored on an exact resume); None: zero, new episodes.
    """

    def __init__(
        self,
        num_envs: int,
        episodes_started: np.ndarray | None = None,
        returns: np.ndarray | None = None,
        lengths: np.ndarray | None = None,
    ) -> None:
        self.num_envs = num_envs
        self.episodes_started: np.ndarray = (
            np.ones(num_envs, dtype=np.int64) if episodes_started is None else episodes_started.copy()
        )
        self.returns = np.zeros(num_envs) if returns is None else returns.astype(np.float64)
        self.lengths = np.zeros(num_envs, dtype=np.int64) if lengths is None else lengths.astype(np.int64)

    @property
    def episode_ids(self) -> np.ndarray:
        return np.arange(self.num_envs) + self.num_envs * (self.episodes_started - 1)


@dataclass(frozen=True)
class Rollout:
    """``T`` steps of ``E`` envs, time-major."""

    observations: np.ndarray
    """``[T, E, obs_dim]`` s_t."""
    actions: np.ndarray
    """``[T, E, act_dim]`` a_t as sampled (unclipped)."""
    rewards: np.ndarray
    """``[T, E]``"""
    terminated: np.ndarray
    """``[T, E]`` bool."""
    truncated: np.ndarray
    """``[T, E]`` bool."""
    final_observations: np.ndarray
    """``[T, E, obs_dim]`` last observation of an episode that ended at t (0 elsewhere)."""
    last_observations: np.ndarray
    """``[E, obs_dim]`` s_T, where the epoch cut the roll-out (bootstrapped)."""
    episode_index: np.ndarray
    """``[T, E]`` run-wide episode number of every sample."""
    episode_returns: np.ndarray
    """``[episodes]`` raw returns of the episodes that ended in this roll-out."""
    episode_lengths: np.ndarray
    simulator_states: np.ndarray | None = None
    """``[steps, state_size]`` env 0's recorded simulator states, if the roll-out recorded them."""


def collect_rollout(
    envs: VectorEnv,
    policy: GaussianPolicy,
    observations: np.ndarray,
    tracker: EpisodeTracker,
    steps_per_env: int,
    rng: np.random.Generator,
) -> Rollout:
    """Step every env ``steps_per_env`` times from ``observations`` with ``policy``'s samples (pi_old).

    Worker groups are served as each becomes ready (no worker waits for another); the
    action noise is drawn up front per (step, env), so the roll-out is the same whatever
    order the workers answer in. ``tracker`` is updated in place (episodes go on into the
    next epoch).

    Raises:
        NonFiniteError: an observation or reward is NaN or inf.
    """
    num_envs, obs_dim = observations.shape
    act_dim = policy.log_std.shape[0]
    noise = rng.standard_normal((steps_per_env, num_envs, act_dim), dtype=np.float32)
    all_observations = np.empty((steps_per_env, num_envs, obs_dim), dtype=np.float32)
    all_actions = np.empty((steps_per_env, num_envs, act_dim), dtype=np.float32)
    rewards = np.empty((steps_per_env, num_envs))
    terminated = np.zeros((steps_per_env, num_envs), dtype=bool)
    truncated = np.zeros((steps_per_env, num_envs), dtype=bool)
    finals = np.zeros((steps_per_env, num_envs, obs_dim), dtype=np.float32)
    episode_index = np.empty((steps_per_env, num_envs), dtype=np.int64)
    last_observations = np.empty((num_envs, obs_dim), dtype=np.float32)
    ended: list[tuple[int, int, float, int]] = []  # (t, env, return, length)
    states: list[np.ndarray] = []  # group 0 answers in step order, so these are in t order
    groups = envs.groups
    steps_done = [0] * len(groups)
    actor = Actor.of(policy)  # pi_old, fixed for the whole roll-out

    def act(group: int, t: int, group_observations: np.ndarray) -> None:
        part = groups[group]
        all_observations[t, part] = group_observations
        actions = actor.act(group_observations, noise[t, part])
        all_actions[t, part] = actions
        envs.send(group, actions)

    episode_ids = tracker.episode_ids  # changes only where an episode ends
    for group, part in enumerate(groups):
        act(group, 0, observations[part])
    remaining = len(groups)
    while remaining:
        group, step = envs.receive()
        part, t = groups[group], steps_done[group]
        if not (
            np.isfinite(step.observations).all()
            and np.isfinite(step.rewards).all()
            and np.isfinite(step.final_observations).all()
        ):
            raise NonFiniteError(f"the env returned a NaN or inf observation or reward at roll-out step {t}")
        if step.simulator_state is not None:
            states.append(step.simulator_state)
        rewards[t, part] = step.rewards
        terminated[t, part] = step.terminated
        truncated[t, part] = step.truncated
        finals[t, part] = step.final_observations
        episode_index[t, part] = episode_ids[part]
        tracker.returns[part] += step.rewards
        tracker.lengths[part] += 1
        if step.terminated.any() or step.truncated.any():  # rare: most steps end no episode
            for offset in np.flatnonzero(step.terminated | step.truncated):
                env_index = part.start + int(offset)
                ended.append((t, env_index, float(tracker.returns[env_index]), int(tracker.lengths[env_index])))
                tracker.returns[env_index] = 0.0
                tracker.lengths[env_index] = 0
                tracker.episodes_started[env_index] += 1
            episode_ids = tracker.episode_ids
        steps_done[group] = t + 1
        if t + 1 < steps_per_env:
            act(group, t + 1, step.observations)
        else:
            last_observations[part] = step.observations
            remaining -= 1
    ended.sort()
    return Rollout(
        observations=all_observations,
        actions=all_actions,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        final_observations=finals,
        last_observations=last_observations,
        episode_index=episode_index,
        episode_returns=np.asarray([episode[2] for episode in ended]),
        episode_lengths=np.asarray([episode[3] for episode in ended], dtype=np.int64),
        simulator_states=np.stack(states) if states else None,
    )
