"""The networks: plain tanh MLPs; acting goes through the learner's own module, row by row."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppg_core.algorithms import ALGORITHMS, NAMES, AlgorithmName
from ppg_core.gaussian import gaussian_log_prob
from ppg_core.networks import GaussianPolicy, ValueFunction, adam
from ppg_core.settings import Settings


def _policy(seed: int) -> GaussianPolicy:
    torch.manual_seed(seed)
    return GaussianPolicy(6, 3, (16, 16), -0.5)


def test_the_mean_is_a_tanh_mlp_written_out() -> None:
    policy = _policy(1)
    observations = torch.randn(50, 6, generator=torch.Generator().manual_seed(1))
    first, middle, last = (module for module in policy.mean_net if isinstance(module, torch.nn.Linear))
    by_hand = last(torch.tanh(middle(torch.tanh(first(observations)))))
    with torch.no_grad():
        mean, log_std = policy(observations)
    torch.testing.assert_close(mean, by_hand.detach(), rtol=0, atol=0)
    assert torch.equal(log_std, torch.full((3,), -0.5))
    assert ValueFunction(6, (16, 16))(observations).shape == (50,)


def test_the_state_dict_keys_are_those_of_the_bundled_batch() -> None:
    """assets/demo_batch_ant.pt and old checkpoints load into the plain modules."""
    assert list(GaussianPolicy(28, 8, (64, 64), -0.5).state_dict()) == [
        "log_std", "mean_net.0.weight", "mean_net.0.bias", "mean_net.2.weight", "mean_net.2.bias",
        "mean_net.4.weight", "mean_net.4.bias",
    ]  # fmt: skip
    assert "net.0.weight" in ValueFunction(28, (64, 64)).state_dict()


def test_acting_is_the_learner_s_policy_and_does_not_depend_on_the_batch_of_envs() -> None:
    policy = _policy(2)
    generator = np.random.default_rng(2)
    observations = generator.standard_normal((4, 6)).astype(np.float32)
    noise = generator.standard_normal((4, 3)).astype(np.float32)
    together = policy.act(observations, noise)
    assert together.dtype == np.float32 and together.shape == (4, 3)
    # Each env alone, or two by two (as two workers would): the very same float32 actions.
    alone = np.concatenate(
        [policy.act(observations[index : index + 1], noise[index : index + 1]) for index in range(4)]
    )
    pairs = np.concatenate([policy.act(observations[:2], noise[:2]), policy.act(observations[2:], noise[2:])])
    assert np.array_equal(together, alone) and np.array_equal(together, pairs)
    # The same network as the learner's: mu(s) + sigma * noise, to float32 rounding.
    with torch.no_grad():
        mean, log_std = policy(torch.from_numpy(observations))
        expected = (mean + torch.exp(log_std) * torch.from_numpy(noise)).numpy()
    np.testing.assert_allclose(together, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(policy.act(observations), mean.numpy(), rtol=0, atol=1e-6)


def test_the_log_density_is_the_same_with_and_without_autograd() -> None:
    """So that d = 0 exactly at iteration 0: the trainer's log pi_old is taken without autograd."""
    policy = _policy(3)
    generator = torch.Generator().manual_seed(3)
    observations, actions = torch.randn(500, 6, generator=generator), torch.randn(500, 3, generator=generator)
    with torch.no_grad():
        reference = policy.log_prob(observations, actions)
    with_autograd = policy.log_prob(observations, actions)
    assert with_autograd.requires_grad and torch.equal(with_autograd.detach(), reference)


@pytest.mark.parametrize("name", NAMES)
def test_a_step_is_adam_on_the_objective_s_autograd_gradient(name: AlgorithmName) -> None:
    """One step of the policy iterations' Adam moves theta by -lr * sign(gradient of -L) (Adam's first step)."""
    policy = _policy(4)
    generator = torch.Generator().manual_seed(4)
    observations, actions = torch.randn(200, 6, generator=generator), torch.randn(200, 3, generator=generator)
    advantages = torch.randn(200, generator=generator)
    with torch.no_grad():
        logp_old = policy.log_prob(observations, actions) - 0.1 * torch.randn(200, generator=generator)
    before = [parameter.detach().clone() for parameter in policy.parameters()]
    optimizer = adam(policy.parameters(), lr=1e-3)
    logp = gaussian_log_prob(actions, *policy(observations))
    (-ALGORITHMS[name].terms(logp, logp_old, advantages, Settings()).mean()).backward()
    gradients = [parameter.grad.clone() for parameter in policy.parameters()]
    optimizer.step()
    for parameter, start, gradient in zip(policy.parameters(), before, gradients, strict=True):
        moved = gradient.abs() > 1e-4  # Adam's eps (1e-8) blurs the sign of tinier ones
        torch.testing.assert_close((parameter - start)[moved], -1e-3 * gradient.sign()[moved], rtol=1e-3, atol=1e-7)
    assert any(bool((gradient != 0).any()) for gradient in gradients)
