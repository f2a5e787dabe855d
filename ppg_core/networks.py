"""The policy and value networks of the paper (Section "Algorithms and Settings"), and the one seam that builds a policy.

Diagonal Gaussian policy whose mean is an MLP and whose log std is a state-independent
parameter (Spinning Up's ``MLPGaussianActor``); a separate MLP for the value. Both are plain
``nn.Sequential`` modules trained with autograd and ``torch.optim.Adam``. The network is
described once, by a :class:`PolicySpec` (the config names it, kept epochs and checkpoints
store it), and built by :func:`build_policy`, which every user of a policy calls: the
trainer, the what-if lab, the robot renderer, eval and the benchmarks. The roll-out acts with
:class:`Actor`, taken from that same module at pi_old.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, get_args

import numpy as np
import torch
from torch import nn

from ppg_core.choices import Activation as Activation  # re-exported beside the modules it names
from ppg_core.gaussian import gaussian_log_prob

ACTIVATIONS: Final[dict[str, Callable[[], nn.Module]]] = {"tanh": nn.Tanh, "relu": nn.ReLU}
"""Each :data:`Activation`'s torch module."""

_NUMPY_ACTIVATIONS: Final[dict[type[nn.Module], Callable[[np.ndarray], np.ndarray]]] = {
    nn.Tanh: np.tanh,
    nn.ReLU: lambda hidden: np.maximum(hidden, np.float32(0.0)),
}
"""The layers :class:`Actor` can evaluate in numpy; a mean network with any other layer acts through torch."""


def mlp(sizes: Sequence[int], activation: Activation = "tanh") -> nn.Sequential:
    """Linear layers with ``activation`` between them, and none after the last (PyTorch's default init)."""
    layers: list[nn.Module] = []
    for index, (size_in, size_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(size_in, size_out))
        if index < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


@dataclass(frozen=True)
class PolicySpec:
    """Everything that builds a policy network besides the env's dimensions.

    The run's config names it (:attr:`ppg_core.config.TrainConfig.policy_spec`); a kept epoch
    and a checkpoint store :meth:`as_dict` under ``policy_spec``, so whatever reads them
    rebuilds the same network with :func:`build_policy`.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy-mean MLP (the paper's 64x64)."""
    activation: Activation = "tanh"
    """The hidden layers' nonlinearity."""
    log_std_init: float = -0.5
    """Initial state-independent log std (std 0.607, entropy 0.919 per dimension)."""

    def as_dict(self) -> dict[str, Any]:
        """Plain values, for torch's weights-only files and JSON."""
        return {"hidden_sizes": list(self.hidden_sizes), "activation": self.activation, "log_std_init": self.log_std_init}

    @classmethod
    def of_state(cls, state: Mapping[str, Any]) -> PolicySpec:
        """The spec a kept epoch or checkpoint stores; a file written before specs were stored
        holds only ``hidden_sizes``, and every such run had tanh layers."""
        stored = state.get("policy_spec")
        if stored is None:
            return cls(hidden_sizes=tuple(int(size) for size in state["hidden_sizes"]))
        activation = stored["activation"]
        if activation not in get_args(Activation):
            raise ValueError(f"unknown policy activation {activation!r}: one of {', '.join(get_args(Activation))}")
        return cls(tuple(int(size) for size in stored["hidden_sizes"]), activation, float(stored["log_std_init"]))


class GaussianPolicy(nn.Module):
    """``pi(a|s) = N(mu(s), diag(exp(log_std))^2)`` with a state-independent ``log_std``."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int],
        log_std_init: float,
        activation: Activation = "tanh",
    ) -> None:
        super().__init__()
        self.mean_net = mlp([obs_dim, *hidden_sizes, act_dim], activation)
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


def build_policy(spec: PolicySpec, obs_dim: int, act_dim: int) -> GaussianPolicy:
    """The policy ``spec`` describes, for an env's observation and action dimensions: the one
    constructor every user of a policy calls."""
    return GaussianPolicy(obs_dim, act_dim, spec.hidden_sizes, spec.log_std_init, spec.activation)


@dataclass(frozen=True)
class Actor:
    """The policy frozen at pi_old for one roll-out (Algorithm 1, line 3), acting outside autograd.

    It is taken from :class:`GaussianPolicy`'s own module, so there is one definition of the
    network. A mean network of Linear layers and the activations numpy knows (tanh, ReLU) is
    evaluated in numpy from copies of those layers: pi_old is fixed for the whole roll-out,
    and a torch module call on one observation costs more dispatch than the few microseconds
    numpy takes, once per env and step (docs/benchmarks.md measures both). Any other mean
    network acts through a frozen copy of the module itself, under ``torch.inference_mode()``.
    The actions agree with the torch module to float32 rounding (tests/test_networks.py);
    pi_old's log-probabilities are the torch module's own, from iteration 0's forward pass on
    the whole batch, so d is exactly 0 at iteration 0 all the same.
    """

    layers: tuple[tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray] | None], ...] | None
    """Per linear layer: ``weight.T [in, out]``, ``bias [out]``, and the activation after it
    (None: none); None when the mean network acts through :attr:`module`."""
    module: nn.Module | None
    """A frozen copy of the mean network, for networks numpy cannot evaluate; else None."""
    std: np.ndarray
    """``[act_dim]`` float32 exp(log_std)."""

    @classmethod
    def of(cls, policy: GaussianPolicy) -> Actor:
        """Take ``policy``'s mean network as it is now."""
        with torch.no_grad():
            std = torch.exp(policy.log_std).numpy().copy()
            layers = _numpy_layers(policy.mean_net)
        if layers is not None:
            return cls(layers, None, std)
        module = copy.deepcopy(policy.mean_net).requires_grad_(False).eval()
        return cls(None, module, std)

    def act(self, observations: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """One float32 action per row of ``observations [E, obs_dim]``: ``mu(s) + sigma * noise``, unclipped.

        ``noise [E, act_dim]`` standard normal draws; None: the mean action. Each row goes
        through the network alone, so an env's action depends on its own observation only,
        not on how many envs are evaluated together (float32 matrix products round
        differently for a ``[4, obs_dim]`` and a ``[2, obs_dim]`` batch): a run's results do
        not depend on ``--num-workers``.
        """
        rows = np.asarray(observations, dtype=np.float32)
        mean = np.empty((len(rows), self.std.shape[0]), dtype=np.float32)
        for index, row in enumerate(rows):
            mean[index] = self._mean(row)
        return mean if noise is None else mean + self.std * noise

    def _mean(self, hidden: np.ndarray) -> np.ndarray:
        if self.layers is None:
            assert self.module is not None
            with torch.inference_mode():
                return self.module(torch.from_numpy(hidden)).numpy()
        for weight, bias, activation in self.layers:
            hidden = hidden @ weight + bias
            if activation is not None:
                hidden = activation(hidden)
        return hidden


def _numpy_layers(
    mean_net: nn.Module,
) -> tuple[tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray] | None], ...] | None:
    """Copies of a Sequential of Linear layers, each followed by at most one activation numpy
    knows (:data:`_NUMPY_ACTIVATIONS`); None for any other network."""
    if not isinstance(mean_net, nn.Sequential):
        return None
    layers: list[tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray] | None]] = []
    for module in mean_net:
        activation = _NUMPY_ACTIVATIONS.get(type(module))
        if isinstance(module, nn.Linear) and module.bias is not None:
            layers.append((module.weight.numpy().T.copy(), module.bias.numpy().copy(), None))
        elif activation is not None and layers and layers[-1][2] is None:
            layers[-1] = (layers[-1][0], layers[-1][1], activation)
        else:
            return None
    return tuple(layers)


class ValueFunction(nn.Module):
    """``V(s)``: a separate MLP (tanh in the paper)."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int], activation: Activation = "tanh") -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, 1], activation)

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
