"""The policy's hand-written backward equals autograd's; the lean fused Adam step equals torch's own."""

from __future__ import annotations

import copy

import pytest
import torch

from ppg_core.networks import FusedAdam, GaussianPolicy, adam, tanh_of_linear
from ppg_core.objectives import ALGORITHMS, gaussian_log_prob, surrogate_terms


def _policy(seed: int) -> GaussianPolicy:
    torch.manual_seed(seed)
    return GaussianPolicy(6, 3, (16, 16), -0.5)


def _steps(policy: GaussianPolicy, optimizer: torch.optim.Optimizer, count: int, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    observations = torch.randn(64, 6, generator=generator)
    actions = torch.randn(64, 3, generator=generator)
    for _ in range(count):
        optimizer.zero_grad(set_to_none=True)
        (-policy.log_prob(observations, actions).mean()).backward()
        optimizer.step()


def test_the_lean_step_is_torch_s_fused_step_bit_for_bit() -> None:
    ours_policy, torch_policy = _policy(3), _policy(3)
    ours = adam(ours_policy.parameters(), lr=3e-3)
    reference = torch.optim.Adam(torch_policy.parameters(), lr=3e-3, fused=True)
    assert isinstance(ours, FusedAdam)
    _steps(ours_policy, ours, 5, seed=1)
    _steps(torch_policy, reference, 5, seed=1)
    # A learning rate changed between epochs (the control room does that), and state reloaded.
    for optimizer in (ours, reference):
        optimizer.param_groups[0]["lr"] = 1e-3
    ours.load_state_dict(copy.deepcopy(ours.state_dict()))
    _steps(ours_policy, ours, 5, seed=2)
    _steps(torch_policy, reference, 5, seed=2)
    for mine, theirs in zip(ours_policy.parameters(), torch_policy.parameters(), strict=True):
        assert torch.equal(mine, theirs)
    for mine, theirs in zip(ours.state.values(), reference.state.values(), strict=True):
        assert all(torch.equal(mine[key], theirs[key]) for key in ("step", "exp_avg", "exp_avg_sq"))
    assert ours.state[next(ours_policy.parameters())]["step"].item() == 10
    assert not torch.equal(next(ours_policy.parameters()), next(_policy(3).parameters())), "the steps moved it"


def test_hooks_and_other_settings_take_torch_s_own_step() -> None:
    policy = _policy(4)
    optimizer = FusedAdam(policy.parameters(), lr=1e-3, fused=True, weight_decay=0.1)
    calls: list[int] = []
    optimizer.register_step_post_hook(lambda *_: calls.append(1))
    _steps(policy, optimizer, 3, seed=3)
    assert calls == [1, 1, 1]
    assert optimizer._plain_case() is None
    plain = adam(_policy(4).parameters(), lr=1e-3)
    assert plain._plain_case() is None, "no state before the first step: torch's step creates it"


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_the_policy_pass_backward_is_autograd_s_gradient(algo: str) -> None:
    """PolicyPass.set_gradients, with autograd's d(-L)/d logp, equals autograd through the whole policy."""
    torch.manual_seed(7)
    policy = GaussianPolicy(6, 3, (16, 16), -0.5).double()
    generator = torch.Generator().manual_seed(8)
    observations = torch.randn(300, 6, generator=generator, dtype=torch.float64)
    actions = torch.randn(300, 3, generator=generator, dtype=torch.float64)
    advantages = torch.randn(300, generator=generator, dtype=torch.float64)
    with torch.no_grad():
        logp_old = policy.log_prob(observations, actions)
        for parameter in policy.parameters():  # away from theta_old, so that some samples clip
            parameter.add_(0.3 * torch.randn(parameter.shape, generator=generator, dtype=torch.float64))
    policy.zero_grad(set_to_none=True)
    # The reference: autograd through the plain tanh MLP (nn.Linear and nn.Tanh modules).
    logp_reference = gaussian_log_prob(actions, policy.mean_net(observations), policy.log_std)
    (-surrogate_terms(algo, logp_reference, logp_old, advantages).mean()).backward()
    reference = [parameter.grad.clone() for parameter in policy.parameters()]
    policy.zero_grad(set_to_none=True)

    forward = policy.log_prob_pass(observations, actions)
    logp = forward.logp.detach().requires_grad_()
    terms = surrogate_terms(algo, logp, logp_old, advantages)
    (grad_logp,) = torch.autograd.grad(-terms.mean(), logp)
    forward.set_gradients(grad_logp)
    for (name, parameter), expected in zip(policy.named_parameters(), reference, strict=True):
        assert parameter.grad.shape == parameter.shape, name
        torch.testing.assert_close(parameter.grad, expected, rtol=1e-10, atol=1e-12, msg=name)
    assert any(expected.abs().max() > 1e-3 for expected in reference), "a gradient the test can tell from zero"
    if algo == "ppg":
        d = (forward.logp - logp_old).detach()
        clipped = ((advantages >= 0) & (d > 0.2)) | ((advantages < 0) & (d < -0.2))
        assert 0 < int(clipped.sum()) < 300 and torch.all(grad_logp[clipped] == 0)


def test_the_pass_s_log_density_is_log_prob_bit_for_bit() -> None:
    """So that d = 0 exactly at iteration 0: the trainer's log pi_old comes from log_prob."""
    policy = _policy(9)
    generator = torch.Generator().manual_seed(9)
    observations, actions = torch.randn(500, 6, generator=generator), torch.randn(500, 3, generator=generator)
    with torch.no_grad():
        reference = policy.log_prob(observations, actions)
        mean, _ = policy(observations)
    forward = policy.log_prob_pass(observations, actions)
    assert torch.equal(forward.logp, reference) and torch.equal(forward.mean, mean)
    assert not forward.logp.requires_grad
    with_autograd = policy.log_prob(observations, actions)  # the out-of-place branch
    assert with_autograd.requires_grad and torch.equal(with_autograd.detach(), reference)


def test_the_hidden_layers_tanh_is_tanh_to_float32_rounding() -> None:
    """2 sigmoid(2y) - 1 with the 2 in the weights: within 2.5e-7 of tanh, in [-1, 1], odd to rounding."""
    generator = torch.Generator().manual_seed(10)
    inputs = torch.randn(4000, 64, generator=generator)
    weight, bias = 0.6 * torch.randn(64, 64, generator=generator), torch.randn(64, generator=generator)
    ours = tanh_of_linear(inputs, weight, bias)
    # tanh in float64 of the same float32 pre-activations (doubling the weights is exact).
    pre_activations = torch.nn.functional.linear(inputs, weight, bias)
    assert torch.equal(torch.nn.functional.linear(inputs, 2.0 * weight, 2.0 * bias), 2.0 * pre_activations)
    reference = torch.tanh(pre_activations.double())
    assert (ours.double() - reference).abs().max().item() <= 2.5e-7
    assert ours.min() >= -1.0 and ours.max() <= 1.0 and ours.min() < -0.99 and ours.max() > 0.99
    assert (tanh_of_linear(-inputs, weight, -bias) + ours).abs().max().item() <= 2.5e-7
    # The policy's mean against the plain tanh MLP: the same network to float32 rounding.
    policy = _policy(11)
    observations = torch.randn(2000, 6, generator=generator)
    with torch.no_grad():
        torch.testing.assert_close(policy(observations)[0], policy.mean_net(observations), rtol=0, atol=1e-6)
