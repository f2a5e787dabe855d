"""GAE and rewards-to-go by hand, with truncation bootstrapping and termination not."""

from __future__ import annotations

import numpy as np
import pytest

from ppg_core.gae import gae_advantages, normalise


def by_hand(rewards, values, last_value, gamma, lam):
    deltas = [r + gamma * v_next - v for r, v, v_next in zip(rewards, values, [*values[1:], last_value], strict=True)]
    advantages, running = [], 0.0
    for delta in reversed(deltas):
        running = delta + gamma * lam * running
        advantages.insert(0, running)
    returns, running = [], last_value
    for reward in reversed(rewards):
        running = reward + gamma * running
        returns.insert(0, running)
    return np.array(advantages), np.array(returns)


@pytest.mark.parametrize("ending", ["terminated", "truncated", "cut"])
def test_three_step_episode_by_hand(ending: str) -> None:
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [0.4], [0.3]])
    bootstrap = 10.0  # V of the state after the last step
    next_values = np.array([[0.4], [0.3], [bootstrap]])
    ends = np.array([[False], [False], [ending != "cut"]])
    if ending == "terminated":
        next_values[2, 0] = 0.0  # a true end has no future
    advantages, returns = gae_advantages(rewards, values, next_values, ends, gamma=gamma, gae_lambda=lam)
    expected_last = 0.0 if ending == "terminated" else bootstrap
    want_adv, want_ret = by_hand([1.0, 2.0, 3.0], [0.5, 0.4, 0.3], expected_last, gamma, lam)
    np.testing.assert_allclose(advantages[:, 0], want_adv)
    np.testing.assert_allclose(returns[:, 0], want_ret)
    # The numbers themselves, for the truncated case: delta_2 = 3 + 0.9 * 10 - 0.3 = 11.7.
    if ending == "truncated":
        assert advantages[2, 0] == pytest.approx(11.7)
        assert returns[2, 0] == pytest.approx(12.0)


def test_an_episode_end_stops_the_recursion_and_envs_are_independent() -> None:
    gamma, lam = 0.99, 0.97
    rewards = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 5.0]])
    values = np.zeros((3, 2))
    next_values = np.zeros((3, 2))
    ends = np.array([[True, False], [False, False], [False, False]])  # env 0 terminated at t=0
    advantages, returns = gae_advantages(rewards, values, next_values, ends, gamma=gamma, gae_lambda=lam)
    assert advantages[0, 0] == pytest.approx(1.0)  # nothing from the next episode leaks back
    assert returns[1, 0] == pytest.approx(1.0 + gamma)
    assert returns[0, 1] == pytest.approx(gamma**2 * 5.0)


def test_normalise_is_mean_zero_population_std_one() -> None:
    values = np.array([1.0, 2.0, 4.0, 7.0])
    normalised = normalise(values)
    assert normalised.mean() == pytest.approx(0.0, abs=1e-12)
    assert normalised.std(ddof=0) == pytest.approx(1.0)
