"""The policy and value networks of the paper (Section "Algorithms and Settings").

Diagonal Gaussian policy whose mean is a tanh MLP and whose log std is a state-independent
parameter (Spinning Up's ``MLPGaussianActor``); a separate tanh MLP for the value. The
policy's forward pass and its written-out backward (:class:`PolicyPass`) are what the 80
policy iterations of an epoch run; the value network trains with autograd.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ppg_core.objectives import gaussian_log_prob, gaussian_log_prob_of_squares, standardised_actions


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Linear layers with tanh between them, and none after the last (PyTorch's default init)."""
    layers: list[nn.Module] = []
    for index, (size_in, size_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(size_in, size_out))
        if index < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def tanh_of_linear(inputs: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``tanh(inputs @ weight.T + bias)``, computed as ``2 sigmoid(2 y) - 1``.

    The identity is exact; the factor 2 inside is folded into the weights, which is exact
    too (a power of two). It is here for speed: on this project's 2-core AMD machines torch's
    tanh (MKL's vector tanh) costs 2.2 times its sigmoid, and the policy iterations
    evaluate two ``[4000, 64]`` hidden layers 81 times an epoch. Its absolute error was at
    most 1.8e-7 on a dense grid of inputs (the test allows 2.5e-7; torch's tanh: 3e-8), the
    rounding step of float32 numbers near 1; near 0 the result is off by that absolute
    step, not by a relative one (tests/test_networks.py).
    """
    doubled = F.linear(inputs, weight * 2.0, bias * 2.0)
    if torch.is_grad_enabled() and (inputs.requires_grad or weight.requires_grad or bias.requires_grad):
        return torch.sigmoid(doubled).mul(2.0).sub_(1.0)  # autograd keeps the sigmoid's output
    return doubled.sigmoid_().mul_(2.0).sub_(1.0)  # the same values, in place


class GaussianPolicy(nn.Module):
    """``pi(a|s) = N(mu(s), diag(exp(log_std))^2)`` with a state-independent ``log_std``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], log_std_init: float) -> None:
        super().__init__()
        self.mean_net = mlp([obs_dim, *hidden_sizes, act_dim])
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))

    @property
    def linear_layers(self) -> list[nn.Linear]:
        return [module for module in self.mean_net if isinstance(module, nn.Linear)]

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [N, obs_dim]`` -> ``(mean [N, act_dim], log_std [act_dim])``."""
        return self._layer_inputs_and_mean(obs)[1], self.log_std

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[N]`` log pi(a|s)."""
        mean, log_std = self(obs)
        return gaussian_log_prob(actions, mean, log_std)

    def log_prob_pass(self, obs: torch.Tensor, actions: torch.Tensor) -> PolicyPass:
        """:meth:`log_prob` without autograd, keeping what its backward needs (:class:`PolicyPass`).

        The same arithmetic as :meth:`log_prob`, so its ``logp`` equals it bit for bit: at
        iteration 0 every ``d`` is exactly zero.
        """
        with torch.no_grad():
            inputs, mean = self._layer_inputs_and_mean(obs)
            log_std = self.log_std.detach()
            z = standardised_actions(actions, mean, log_std)
            z_squared = z.square()
            logp = gaussian_log_prob_of_squares(z_squared, log_std)
        return PolicyPass(self, inputs, mean, log_std, z, z_squared, logp)

    def _layer_inputs_and_mean(self, obs: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """The mean MLP (Linear, tanh, ..., Linear), with every linear layer's input: the
        observations, then each hidden layer's tanh output."""
        layers = self.linear_layers
        inputs = [obs]
        for layer in layers[:-1]:
            inputs.append(tanh_of_linear(inputs[-1], layer.weight, layer.bias))
        return tuple(inputs), F.linear(inputs[-1], layers[-1].weight, layers[-1].bias)


@dataclass(frozen=True)
class PolicyPass:
    """One forward pass of the policy's log-density over a batch, made without autograd, and its backward.

    The policy iterations take 80 full-batch gradient steps an epoch. The gradient of the
    objective with respect to each ``log pi(a_i|s_i)`` is the one part where the algorithms
    differ (autograd takes it, over ``[N]`` vectors). The rest, through the Gaussian
    log-density and the tanh MLP, is the same for all four and is written out in
    :meth:`set_gradients`: with autograd's graph of it, ``bench/whatif.py``'s bare loop took
    0.445 s against 0.426 s. A test checks it against autograd for every algorithm.
    """

    policy: GaussianPolicy
    inputs: tuple[torch.Tensor, ...]
    """Each linear layer's input: ``[N, obs_dim]`` observations, then ``[N, hidden]`` tanh outputs."""
    mean: torch.Tensor
    """``[N, act_dim]``"""
    log_std: torch.Tensor
    """``[act_dim]``, detached."""
    z: torch.Tensor
    """``[N, act_dim]`` ``(a - mu) / sigma``."""
    z_squared: torch.Tensor
    logp: torch.Tensor
    """``[N]`` log pi(a|s)."""

    def set_gradients(self, grad_logp: torch.Tensor) -> None:
        """Set every policy parameter's ``.grad`` to the gradient of ``sum_i grad_logp_i * log pi(a_i|s_i)``.

        ``d log pi / d mu_j = z_j / sigma_j`` and ``d log pi / d log sigma_j = z_j^2 - 1``;
        then back through each linear layer (``W^T``) and tanh (``1 - tanh^2``).
        """
        with torch.no_grad():
            grad = self.z.mul(grad_logp.unsqueeze(1)).mul_(torch.exp(-self.log_std))
            log_std_grad = grad_logp @ self.z_squared - grad_logp.sum()
            ones = torch.ones(grad.shape[0], dtype=grad.dtype)
            layers = self.policy.linear_layers
            for index in range(len(layers) - 1, -1, -1):
                layer = layers[index]
                layer.weight.grad = grad.t() @ self.inputs[index]
                layer.bias.grad = grad.t() @ ones  # the column sums of grad
                if index:
                    grad = torch.ops.aten.tanh_backward(grad @ layer.weight, self.inputs[index])
            self.policy.log_std.grad = log_std_grad


def adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as the paper's full-batch updates use it, in torch's fused form: the same update
    rule in one kernel per step (a third of the time of the per-parameter loop; the what-if
    lab runs 80 of them in under half a second). The trainer and the what-if lab share it,
    so a re-run takes the very same steps as the run."""
    return FusedAdam(parameters, lr=lr, fused=True)


class FusedAdam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)`` whose step calls the fused kernel without torch.optim's bookkeeping.

    On the paper's small networks, torch.optim's step costs twice its kernel in per-call
    Python work (grouping the tensors by device and dtype, checks, hooks): about a tenth of
    a millisecond, 80 times an epoch. When the optimizer is in the plain case the trainer
    uses (one parameter group, every parameter with a gradient and Adam state, no amsgrad,
    weight decay or maximize), :meth:`step` calls the same two kernels torch's fused path
    calls, in the same order, so the steps are bit-identical (a test). In any other case it
    takes torch's own step. Step hooks run either way: torch.optim wraps this ``step`` in
    its hook-calling wrapper as it wraps Adam's.
    """

    def step(self, closure=None):  # type: ignore[override]
        lists = None if closure is not None else self._plain_case()
        if lists is None:
            return _torch_adam_step(self, closure)
        group = self.param_groups[0]
        params, grads, exp_avgs, exp_avg_sqs, steps = lists
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
        return None

    def _plain_case(self) -> tuple[list[torch.Tensor], ...] | None:
        """The tensor lists for the fused kernel, or None when torch's own step must run."""
        if len(self.param_groups) != 1:
            return None
        group = self.param_groups[0]
        if not group["fused"] or group["amsgrad"] or group["weight_decay"] != 0 or group["maximize"]:
            return None
        if group["capturable"] or group["differentiable"] or not isinstance(group["lr"], float):
            return None
        params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
        for parameter in group["params"]:
            state = self.state.get(parameter)
            if parameter.grad is None or not state or parameter.grad.is_sparse or parameter.device.type != "cpu":
                return None  # torch's step creates the state, or skips the parameter
            if parameter.dtype != group["params"][0].dtype:
                return None  # the kernel takes one dtype
            params.append(parameter)
            grads.append(parameter.grad)
            exp_avgs.append(state["exp_avg"])
            exp_avg_sqs.append(state["exp_avg_sq"])
            steps.append(state["step"])
        return params, grads, exp_avgs, exp_avg_sqs, steps


def _torch_adam_step(optimizer: torch.optim.Adam, closure):
    """Adam's own step, without the hook wrapper torch.optim puts on ``Adam.step`` once an
    Adam exists: FusedAdam.step has its own, which has run the hooks already."""
    step = torch.optim.Adam.step
    if getattr(step, "hooked", False):
        step = step.__wrapped__  # type: ignore[attr-defined]
    return step(optimizer, closure)


class ValueFunction(nn.Module):
    """``V(s)``: a separate tanh MLP."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs [N, obs_dim]`` -> ``[N]``."""
        return self.net(obs).squeeze(-1)


class NumpyActor:
    """A frozen numpy copy of the policy, for acting during the roll-out.

    pi_old is fixed for a whole roll-out (Algorithm 1, line 3), so acting needs no autograd:
    a few small float32 matrix products in numpy cost a few microseconds a step, where a
    torch forward call costs tens. The log-probabilities of the actions are computed
    afterwards, in one batch, by the torch policy itself, so that at iteration 0 ``d`` is
    exactly zero.
    """

    def __init__(self, policy: GaussianPolicy) -> None:
        layers = policy.linear_layers
        with torch.no_grad():
            self._weights = [layer.weight.detach().numpy().T.copy() for layer in layers]
            self._biases = [layer.bias.detach().numpy().copy() for layer in layers]
            self.std = torch.exp(policy.log_std).detach().numpy().copy()

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """``obs [E, obs_dim]`` -> ``[E, act_dim]`` float32."""
        hidden = obs.astype(np.float32, copy=False)
        last = len(self._weights) - 1
        for index, (weight, bias) in enumerate(zip(self._weights, self._biases, strict=True)):
            hidden = hidden @ weight + bias
            if index < last:
                hidden = np.tanh(hidden)
        return hidden

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One action per row of ``obs``: ``mu(s) + std * noise``, float32, unclipped."""
        mean = self.mean(obs)
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        return mean + self.std * noise
