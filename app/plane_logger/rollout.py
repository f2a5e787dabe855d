"""One roll-out as the plane logger holds it: pi_old's values, and what the current pass has seen."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.distributions import Distribution

from .distributions import exact_kl_and_entropy, parameters_of, rebuilt, take
from .inputs import PlaneLogError, as_indices, as_vector

Evaluate = Callable[[], tuple[torch.Tensor, Distribution | None]]
"""``() -> (log_prob [N], distribution or None)``: pi_theta on the whole roll-out, now."""


@dataclass
class Rollout:
    """One roll-out as the plane needs it."""

    epoch: int
    advantages: torch.Tensor
    """``[N]`` float32, normalised over the whole roll-out (the rollout meaning's x)."""
    log_prob_old: torch.Tensor
    distribution_old: Distribution | None
    evaluate: Evaluate | None
    env_index: np.ndarray
    step_index: np.ndarray
    episode_index: np.ndarray
    env_steps: int
    steps: int = 0
    """Gradient steps so far."""
    passes: int = 0
    """Passes completed."""
    snapshots: int = 0
    max_abs_d_first_step: float = math.nan
    outside_band: int = 0
    """Samples outside PPO's ratio band over every step of this roll-out (SB3's clip fraction x samples)."""
    stepped_samples: int = 0
    episode_returns: list[float] = field(default_factory=list)
    """Episodes that ended while this roll-out was collected."""
    episode_lengths: list[float] = field(default_factory=list)
    seen: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    pass_advantages: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pass_log_ratio: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pass_distribution: dict[str, torch.Tensor] | None = None
    """The parameters of pi_theta as each sample's step saw it, this pass (:func:`parameters_of`):
    the exact KL and the entropy are computed once per snapshot from them, not at every step."""
    pass_has_distribution: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def count(self) -> int:
        return int(self.advantages.shape[0])

    def minibatch(self, indices: Any, advantages: Any, log_prob: Any) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """A step's samples, the advantages its loss used and d = log_prob - pi_old's, as the loss
        subtracts them (float32)."""
        picked = as_indices(indices, self.count)
        size = int(picked.shape[0])
        adv = as_vector("advantages", advantages, size)
        new = as_vector("log_prob", log_prob, size, grad_ok=True)
        return picked, adv, new - self.log_prob_old[torch.from_numpy(picked)]

    def start_pass(self) -> None:
        count = self.count
        self.seen = np.zeros(count, bool)
        self.pass_advantages = np.zeros(count, np.float32)
        self.pass_log_ratio = np.zeros(count, np.float32)
        self.pass_has_distribution = np.zeros(count, bool)

    def keep_distribution(self, distribution: Distribution, index: torch.Tensor, picked: np.ndarray) -> None:
        """Keep the parameters of the step's pi_theta for its samples ``index``."""
        kept = self.pass_distribution = self.pass_distribution or {}
        with torch.no_grad():
            for name, value in parameters_of(distribution).items():
                if value.dim() == 0 or value.shape[0] != index.shape[0]:
                    raise PlaneLogError(
                        f"distribution's {name} has shape {tuple(value.shape)}: give pi_theta on the "
                        f"minibatch's {index.shape[0]} states (batch first)"
                    )
                buffer = kept.get(name)
                if buffer is None or buffer.shape[1:] != value.shape[1:] or buffer.dtype != value.dtype:
                    buffer = kept[name] = torch.zeros((self.count, *value.shape[1:]), dtype=value.dtype)
                buffer[index] = value.detach().to("cpu")
        self.pass_has_distribution[picked] = True

    def pass_kl_and_entropy(self, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per chosen sample: KL(new || old), KL(old || new) and the entropy of pi_theta as its
        step saw it (NaN where a step gave no distribution)."""
        nan = np.full(chosen.shape[0], math.nan)
        if (
            self.distribution_old is None
            or self.pass_distribution is None
            or chosen.size == 0
            or not self.pass_has_distribution[chosen].all()
        ):
            return nan, nan, nan
        index = torch.from_numpy(chosen)
        new = rebuilt(self.distribution_old, {name: value[index] for name, value in self.pass_distribution.items()})
        forward, reverse, entropy = exact_kl_and_entropy(new, take(self.distribution_old, index), chosen.shape[0])
        return forward.numpy(), reverse.numpy(), entropy.numpy()
