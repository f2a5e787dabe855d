"""The policy and value networks of the paper (Section "Algorithms and Settings").

Diagonal Gaussian policy whose mean is a tanh MLP and whose log std is a state-independent
parameter (Spinning Up's ``MLPGaussianActor``); a separate tanh MLP for the value. Both are
plain ``nn.Sequential`` modules trained with autograd and ``torch.optim.Adam``. The roll-out
acts with :class:`Actor`, a numpy copy of that same module's layers taken at pi_old.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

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

    def act(self, observations: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """:meth:`Actor.act` at the current parameters (for a few actions; a roll-out takes one :class:`Actor`)."""
        return Actor.of(self).act(observations, noise)


@dataclass(frozen=True)
class Actor:
    """The policy frozen at pi_old for one roll-out (Algorithm 1, line 3), acting in numpy.

    It holds copies of :class:`GaussianPolicy`'s own layers, so there is one definition of
    the network; numpy only evaluates it: pi_old is fixed for the whole roll-out, so acting
    needs no autograd, and a torch module call on one observation costs tens of
    microseconds of dispatch against a few for numpy, once per env and step. The actions
    agree with the torch module to float32 rounding (tests/test_networks.py); pi_old's
    log-probabilities are the torch module's own, from iteration 0's forward pass on the
    whole batch, so d is exactly 0 at iteration 0 all the same.
    """

    layers: tuple[tuple[np.ndarray, np.ndarray, bool], ...]
    """Per linear layer: ``weight.T [in, out]``, ``bias [out]``, and whether a tanh follows it."""
    std: np.ndarray
    """``[act_dim]`` float32 exp(log_std)."""

    @classmethod
    def of(cls, policy: GaussianPolicy) -> Actor:
        """Copy ``policy``'s layers; its mean network may hold Linear and Tanh modules only."""
        layers: list[tuple[np.ndarray, np.ndarray, bool]] = []
        with torch.no_grad():
            for module in policy.mean_net:
                if isinstance(module, nn.Linear):
                    layers.append((module.weight.numpy().T.copy(), module.bias.numpy().copy(), False))
                elif isinstance(module, nn.Tanh) and layers and not layers[-1][2]:
                    layers[-1] = (*layers[-1][:2], True)
                else:
                    raise TypeError(f"Actor evaluates Linear and Tanh layers in numpy, not {module}: extend Actor.of")
            std = torch.exp(policy.log_std).numpy().copy()
        return cls(tuple(layers), std)

    def act(self, observations: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """One float32 action per row of ``observations [E, obs_dim]``: ``mu(s) + sigma * noise``, unclipped.

        ``noise [E, act_dim]`` standard normal draws; None: the mean action. Each row goes
        through the network alone, so an env's action depends on its own observation only,
        not on how many envs are evaluated together (float32 matrix products round
        differently for a ``[4, obs_dim]`` and a ``[2, obs_dim]`` batch): a run's results do
        not depend on ``--num-workers``.
        """
        rows = np.asarray(observations, dtype=np.float32)
        mean = np.stack([self._mean(row) for row in rows])
        return mean if noise is None else mean + self.std * noise

    def _mean(self, hidden: np.ndarray) -> np.ndarray:
        for weight, bias, tanh in self.layers:
            hidden = hidden @ weight + bias
            if tanh:
                hidden = np.tanh(hidden)
        return hidden


class ValueFunction(nn.Module):
    """``V(s)``: a separate tanh MLP."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs [N, obs_dim]`` -> ``[N]``."""
        return self.net(obs).squeeze(-1)


def adam(parameters: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam as the paper's full-batch updates use it, in torch's fused (one kernel per step) form.

    The trainer and the what-if lab share it, so a re-run takes the very same steps as the run.
    """
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def set_learning_rate(optimizer: torch.optim.Optimizer, learning_rate: float) -> None:
    """Steer ``optimizer`` to ``learning_rate``, keeping its moment estimates."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate
