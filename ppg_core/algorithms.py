"""The table of algorithms: each one's objective, clip rule, iteration count and early stop.

The five objectives of the paper (Byun, Kim and Wang, AAAI 2021) share everything in
Algorithm 1 but the objective maximised in its line 13. Each objective below is written as
the paper's equation, as per-sample terms whose mean is the objective; the registry
:data:`ALGORITHMS` says the rest. Adding an algorithm is one objective function, one entry
in :data:`ALGORITHMS` and its name in :data:`AlgorithmName` (a test checks the two agree).
See docs/algorithms.md for the math.

Notation: ``d = log pi_theta(a|s) - log pi_old(a|s)``, ``r = exp(d)``, ``A`` the normalised
GAE advantage. Shapes: ``logp``, ``logp_old``, ``adv`` and the returned terms are ``[N]``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TypeGuard, get_args

import torch

from ppg_core.choices import DEFAULT_POLICY_ITERATIONS as ITERATIONS
from ppg_core.choices import AlgorithmName as AlgorithmName  # re-exported: the registry's keys
from ppg_core.plane import CLIP_RULES as CLIP_RULES  # the rules are the plane's; re-exported beside the algorithms
from ppg_core.plane import NO_CLIP, PPG_CLIP, PPO_CLIP, ClipRule
from ppg_core.settings import Settings

Objective = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, Settings], torch.Tensor]
"""``(logp [N], logp_old [N], adv [N], settings) -> terms [N]``, differentiable in ``logp``."""


# --------------------------------------------------------------------------------------
# The objectives (to be maximised; their mean over the N samples is the objective)
# --------------------------------------------------------------------------------------


def loss_vpg(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
    """Eq. Loss_VPG: ``log pi_theta(a|s) A``, the policy-gradient theorem's objective."""
    return logp * adv


def loss_ppg_nclip(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
    """Eq. Loss_PPG_NCLIP: ``d A``. ``logp_old`` is a constant, so its gradient is VPG's at every theta."""
    return (logp - logp_old) * adv


def loss_ppg(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
    """Eq. Loss_PPG: ``A delta`` with ``delta = min(d, u_b)`` for ``A >= 0`` and ``max(d, l_b)`` for ``A < 0``.

    A clipped sample's term is a constant, so its gradient is exactly zero.
    """
    d = logp - logp_old
    delta = torch.where(adv >= 0, torch.clamp(d, max=settings.upper), torch.clamp(d, min=settings.lower))
    return adv * delta


def loss_ppo(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
    """Eq. Loss_PPO: ``min(r A, clip(r, 1 - eps, 1 + eps) A)``."""
    ratio = torch.exp(logp - logp_old)
    clipped = torch.clamp(ratio, 1.0 - settings.clip_ratio, 1.0 + settings.clip_ratio)
    return torch.minimum(ratio * adv, clipped * adv)


def loss_ppo_nclip(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
    """Eq. L^PPO_NCLIP (beside Loss_PPO): ``r A``, PPO without its clip.

    Its gradient ``r A grad log pi`` is VPG's only at theta_old (r = 1); after the first step
    each sample's term is weighted by its ratio, unlike PPG-NCLIP's.
    """
    return torch.exp(logp - logp_old) * adv


# Clip rules (where each algorithm stops pushing, drawn as two lines in the plane) are the
# plane's: ppg_core.plane defines them, and they are re-exported here with the algorithms.


# --------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Algorithm:
    """One row of the table."""

    name: AlgorithmName
    objective: Objective
    clip_rule: ClipRule
    """The rule the algorithm applies to its own samples."""
    default_iterations: int
    """n of Algorithm 1 unless ``--max-iterations`` says otherwise."""
    stops_early: bool
    """Whether the early stop (lines 9-11) applies."""
    summary: str

    def terms(self, logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, settings: Settings) -> torch.Tensor:
        """``[N]`` per-sample terms of the objective; their mean is the objective."""
        return self.objective(logp, logp_old, adv, settings)


ALGORITHMS: Mapping[AlgorithmName, Algorithm] = {
    "ppg": Algorithm("ppg", loss_ppg, PPG_CLIP, ITERATIONS["ppg"], True, "clipped in the advantage-policy plane"),
    "ppo": Algorithm("ppo", loss_ppo, PPO_CLIP, ITERATIONS["ppo"], True, "clipped probability ratio"),
    "vpg": Algorithm("vpg", loss_vpg, NO_CLIP, ITERATIONS["vpg"], False, "one policy-gradient step"),
    "ppg-nclip": Algorithm("ppg-nclip", loss_ppg_nclip, NO_CLIP, ITERATIONS["ppg-nclip"], True, "PPG without clipping"),
    "ppo-nclip": Algorithm("ppo-nclip", loss_ppo_nclip, NO_CLIP, ITERATIONS["ppo-nclip"], True, "PPO without clipping"),
}

NAMES: tuple[AlgorithmName, ...] = get_args(AlgorithmName)


def is_algorithm_name(name: str) -> TypeGuard[AlgorithmName]:
    """Whether ``name`` is a row of :data:`ALGORITHMS`."""
    return name in ALGORITHMS


def algorithm(name: str) -> Algorithm:
    """The registry's row for ``name``; ValueError naming the choices for an unknown one."""
    if not is_algorithm_name(name):
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]
