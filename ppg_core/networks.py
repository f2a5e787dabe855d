"""The policy and value networks of the paper (Section "Algorithms and Settings").

Diagonal Gaussian policy whose mean is a tanh MLP and whose log std is a state-independent
parameter (Spinning Up's ``MLPGaussianActor``); a separate tanh MLP for the value.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ppg_core.objectives import gaussian_log_prob


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Linear layers with tanh between them, and none after the last (PyTorch's default init)."""
    layers: list[nn.Module] = []
    for index, (size_in, size_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(size_in, size_out))
        if index < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """``pi(a|s) = N(mu(s), diag(exp(log_std))^2)`` with a state-independent ``log_std``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], log_std_init: float) -> None:
        super().__init__()
        self.mean_net = mlp([obs_dim, *hidden_sizes, act_dim])
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [N, obs_dim]`` -> ``(mean [N, act_dim], log_std [act_dim])``."""
        return self.mean_net(obs), self.log_std

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[N]`` log pi(a|s)."""
        mean, log_std = self(obs)
        return gaussian_log_prob(actions, mean, log_std)


def adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as the paper's full-batch updates use it, in torch's fused form: the same update
    rule in one kernel per step (a third of the time of the per-parameter loop; the what-if
    lab runs 80 of them in under a second). The trainer and the what-if lab share it, so a
    re-run takes the very same steps as the run."""
    return torch.optim.Adam(parameters, lr=lr, fused=True)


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
        layers = [module for module in policy.mean_net if isinstance(module, nn.Linear)]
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
