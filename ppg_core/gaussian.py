"""The Gaussian policy's distribution, as pure functions of tensors: log-density, entropy, KL.

The policy is a diagonal Gaussian (:class:`ppg_core.networks.GaussianPolicy`); these give its
log-probabilities (whose difference is the plane's d), its entropy and the exact KL between two
of them. No state, no I/O. Shapes: ``[N, act_dim]`` means, ``[act_dim]`` log std. The math is in
docs/algorithms.md.
"""

from __future__ import annotations

import math
from typing import Final

import torch

# 0.5 * log(2 * pi * e): the differential entropy of a unit Gaussian, per dimension.
_HALF_LOG_2PI_E: Final[float] = 0.5 * (1.0 + math.log(2.0 * math.pi))
_HALF_LOG_2PI: Final[float] = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over action dimensions.

    ``log pi(a|s) = sum_j -z_j^2 / 2 - log sigma_j - log(2 pi) / 2`` with ``z = (a - mu) / sigma``.

    Args:
        actions: ``[N, act_dim]`` the sampled actions.
        mean: ``[N, act_dim]`` the policy means.
        log_std: ``[act_dim]`` or ``[N, act_dim]`` the log standard deviations.

    Returns:
        ``[N]`` ``log pi(a|s)``.
    """
    z = (actions - mean) * torch.exp(-log_std)
    return -0.5 * z.square().sum(dim=-1) - (log_std.sum(dim=-1) + z.shape[-1] * _HALF_LOG_2PI)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Differential entropy per action dimension, averaged over dimensions (and samples).

    This is the scale Spinning Up logs and the paper's Table 1 uses: with the initial
    ``log_std = -0.5`` it is ``0.5 * log(2 pi e) - 0.5 = 0.919``.

    Args:
        log_std: ``[act_dim]`` or ``[N, act_dim]``.

    Returns:
        A scalar tensor.
    """
    return (_HALF_LOG_2PI_E + log_std).mean()


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """Analytic ``KL(p || q)`` between diagonal Gaussians, summed over dimensions, averaged over states.

    The paper's exact KL is ``KL(pi_theta || pi_old)``: pass the current policy as ``p``.

    Args:
        mean_p, mean_q: ``[N, act_dim]``.
        log_std_p, log_std_q: ``[act_dim]`` or ``[N, act_dim]``.

    Returns:
        A scalar tensor, ``>= 0``.
    """
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    mean_term = (mean_p - mean_q).square() * torch.exp(-2.0 * log_std_q)
    per_dim = 0.5 * (var_ratio + mean_term - 1.0) - (log_std_p - log_std_q)
    return per_dim.sum(dim=-1).mean()
