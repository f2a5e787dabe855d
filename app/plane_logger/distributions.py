"""The per-sample quantities of a policy's distribution that the plane needs: log-probabilities
summed over action dimensions, the exact KL both ways, and the entropy, for the Normal,
Independent Normal and Categorical distributions that PPO loops use."""

from __future__ import annotations

import numpy as np
import torch
from torch.distributions import Categorical, Distribution, Independent, Normal, kl_divergence

from .inputs import PlaneLogError


def per_sample(values: torch.Tensor, count: int) -> torch.Tensor:
    """``[N]`` from ``[N]`` or ``[N, ...]`` (a Normal's per-dimension values summed, as its
    joint log-density sums them)."""
    return values.reshape(count, -1).sum(dim=1) if values.dim() > 1 else values


def parameters_of(distribution: Distribution) -> dict[str, torch.Tensor]:
    """The tensors that define a Normal, an Independent Normal or a Categorical, each with the
    batch as its first dimension (see :func:`rebuilt`)."""
    if isinstance(distribution, Normal):
        return {"loc": distribution.loc, "scale": distribution.scale}
    if isinstance(distribution, Categorical):
        return {"logits": distribution.logits}
    if isinstance(distribution, Independent):
        return parameters_of(distribution.base_dist)
    raise PlaneLogError(
        f"exact KL needs a Normal or Categorical distribution, got {type(distribution).__name__}: "
        "pass distribution_old=None for the estimators only"
    )


def rebuilt(like: Distribution, parameters: dict[str, torch.Tensor]) -> Distribution:
    """A distribution of ``like``'s kind with other :func:`parameters_of` (another batch of samples)."""
    if isinstance(like, Normal):
        return Normal(parameters["loc"], parameters["scale"], validate_args=False)
    if isinstance(like, Categorical):
        return Categorical(logits=parameters["logits"], validate_args=False)
    if isinstance(like, Independent):
        return Independent(rebuilt(like.base_dist, parameters), like.reinterpreted_batch_ndims, validate_args=False)
    raise PlaneLogError(f"exact KL needs a Normal or Categorical distribution, got {type(like).__name__}")


def take(distribution: Distribution, indices: torch.Tensor | np.ndarray) -> Distribution:
    """The distribution of the samples ``indices`` (a batch of a Normal, an Independent Normal or a Categorical)."""
    return rebuilt(distribution, {name: value[indices] for name, value in parameters_of(distribution).items()})


@torch.no_grad()
def exact_kl_and_entropy(
    new: Distribution, old: Distribution, count: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per sample: KL(new || old) (the paper's direction), KL(old || new), and the entropy per
    action dimension of ``new``, all float64 ``[N]``."""
    forward = per_sample(kl_divergence(new, old).double(), count)
    reverse = per_sample(kl_divergence(old, new).double(), count)
    entropy = new.entropy().double()
    entropy = entropy.reshape(count, -1).mean(dim=1) if entropy.dim() > 1 else entropy
    return forward, reverse, entropy
