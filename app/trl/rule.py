"""TRL's clip rule and the pure functions of the tensors ``_compute_loss`` sees.

Nothing here reads a trainer: each function takes the loss's own tensors and mirrors one step of
TRL's ``_compute_loss`` (same operations, same dtype), so tests/test_trl.py can check it against
TRL's logged metrics and the hook (:mod:`.capture`) can build a snapshot from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import torch

from ppg_core.plane import PointClass

MIN_CLIP_LOSSES: Final = frozenset({"grpo", "bnpo", "dr_grpo", "dapo", "luspo"})
"""GRPOTrainer's loss types with PPO's ``-min(r A, clip(r, 1 - eps_low, 1 + eps_high) A)``."""

Level = Literal["token", "sequence"]
"""What a point is: one completion token, or one completion (one ratio per sequence)."""


# ---- the rule --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrlClipRule:
    """The clip rule of one TRL run, read from the trainer (GRPOConfig's fields)."""

    loss_type: str
    """GRPOTrainer's ``loss_type`` ("dapo" by default); ``"rloo"`` for RLOOTrainer."""
    epsilon_low: float
    """``epsilon``: a ratio below ``1 - epsilon_low`` with ``A < 0`` is clipped (0.2 by default)."""
    epsilon_high: float
    """A ratio above ``1 + epsilon_high`` with ``A > 0`` is clipped (DAPO recommends 0.28).
    For ``cispo`` it is the cap of the importance weight itself (ScaleRL's eps_max, 5.0)."""
    delta: float | None = None
    """INTELLECT-2's two-sided clip: the ratio of an ``A < 0`` token is capped at ``delta``
    (recommended ``> 1 + epsilon_high``); None when not set."""
    importance_sampling_level: Level = "token"
    """``"token"``: one ratio per token; ``"sequence"`` (GSPO): ``exp(mean of d over the completion)``."""
    sequence_ratio: Literal["mean", "sum"] = "mean"
    """How a sequence's log-ratio is made from its tokens': GRPO's masked mean, RLOO's masked sum."""

    @property
    def has_min_clip(self) -> bool:
        """True for the losses with PPO's min() clip (and RLOO's): a clipped token has no gradient."""
        return self.loss_type in MIN_CLIP_LOSSES or self.loss_type == "rloo"

    @property
    def upper_line(self) -> float:
        """The clip line the plane draws for ``A > 0``: ``d = log(1 + epsilon_high)``
        (``log(epsilon_high)`` for cispo, whose cap is on the weight itself); +inf without a clip."""
        if self.loss_type == "cispo":
            return math.log(self.epsilon_high)
        return math.log1p(self.epsilon_high) if self.has_min_clip else math.inf

    @property
    def lower_line(self) -> float:
        """The clip line for ``A < 0``: ``d = log(1 - epsilon_low)``; -inf where nothing clips below."""
        return math.log1p(-self.epsilon_low) if self.has_min_clip and self.epsilon_low < 1 else -math.inf

    @property
    def delta_line(self) -> float | None:
        """The two-sided clip's line for ``A < 0``: ``d = log(delta)``; None when delta is not set."""
        return math.log(self.delta) if self.delta is not None and self.loss_type in MIN_CLIP_LOSSES else None

    @property
    def metric_names(self) -> tuple[str, ...]:
        """The TRL metrics this rule's counts equal (:meth:`ClipCounts.as_trl_metrics`)."""
        if self.has_min_clip:
            return ("clip_ratio/low_mean", "clip_ratio/high_mean", "clip_ratio/region_mean")
        if self.loss_type == "cispo":
            return ("cispo_clip_ratio",)
        return ()


# ---- pure functions of the tensors _compute_loss sees ----------------------------------------------


def loss_mask(completion_mask: torch.Tensor, tool_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, T]`` the tokens the loss and TRL's metrics see: ``completion_mask``, times ``tool_mask``
    where the inputs carry one (tool-call output tokens out), as ``_compute_loss`` builds it."""
    return completion_mask if tool_mask is None else completion_mask * tool_mask


def token_log_ratio(per_token_logps: torch.Tensor, old_per_token_logps: torch.Tensor | None) -> torch.Tensor:
    """``[B, T]`` ``d = log pi_theta - log pi_old`` per token, exactly as ``_compute_loss``:
    without old log-probabilities (TRL's on-policy shortcut) pi_old is ``per_token_logps.detach()``,
    so ``d`` is exactly 0. Same operation, same dtype as TRL (no promotion of ours)."""
    old = per_token_logps.detach() if old_per_token_logps is None else old_per_token_logps
    return per_token_logps.detach() - old


def importance_log_weights(log_ratio: torch.Tensor, mask: torch.Tensor, level: Level) -> torch.Tensor:
    """GRPOTrainer's ``log_importance_weights``: ``[B, T]`` at token level, ``[B, 1]`` the
    masked mean of ``d`` over each completion at sequence level (GSPO).

    Args:
        log_ratio: ``[B, T]`` from :func:`token_log_ratio`. mask: ``[B, T]`` from :func:`loss_mask`.
    """
    if level == "token":
        return log_ratio
    if level == "sequence":
        return ((log_ratio * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)).unsqueeze(-1)
    raise ValueError(f"unknown importance_sampling_level {level!r}: TRL knows 'token' and 'sequence'")


def rloo_log_ratio(
    per_token_logps: torch.Tensor, completion_mask: torch.Tensor, old_logps: torch.Tensor
) -> torch.Tensor:
    """``[B]`` RLOOTrainer's sequence log-ratio: ``sum(log pi_theta * mask) - old_logps``."""
    return (per_token_logps.detach() * completion_mask).sum(1) - old_logps


@dataclass(frozen=True)
class ClipFlags:
    """Boolean tensors, each of the log-weights' shape: which points TRL's rule marks."""

    low: torch.Tensor
    """TRL's ``is_low_clipped``: ``r < 1 - epsilon_low`` and ``A < 0`` (min-clip losses)."""
    high: torch.Tensor
    """TRL's ``is_high_clipped`` (``r > 1 + epsilon_high`` and ``A > 0``), or cispo's
    ``is_cispo_clipped`` (``r > epsilon_high`` and ``A > 0``: the weight capped, gradient kept)."""
    two_sided: torch.Tensor
    """Clipped by delta's two-sided clip: ``A < 0`` and ``r > delta`` outside ``[1 - eps_low, 1 + eps_high]``,
    where the loss's ``max(min(r, delta), clip(r))`` no longer depends on r. Never set without delta."""


def clip_flags(advantages: torch.Tensor, log_weights: torch.Tensor, rule: TrlClipRule) -> ClipFlags:
    """TRL's own clip rule on its own ratio ``coef_1 = exp(log_weights)``, compared with its own
    scalars, so each flag is TRL's bit for bit (``_compute_loss``'s metric block).

    Args:
        advantages: ``[B, 1]`` (or ``[B, T]``, ``[B]`` for RLOO) as the loss broadcasts them.
        log_weights: ``[B, T]`` or ``[B, 1]`` from :func:`importance_log_weights`; ``[B]`` for RLOO.
    """
    coef_1 = torch.exp(log_weights)
    if coef_1.dim() == advantages.dim():  # the usual case, without torch.broadcast_shapes' Python cost
        shape = torch.Size(max(a, b) for a, b in zip(coef_1.shape, advantages.shape, strict=True))
    else:
        shape = torch.broadcast_shapes(coef_1.shape, advantages.shape)
    none = torch.zeros(shape, dtype=torch.bool, device=coef_1.device)
    if rule.has_min_clip:
        two_sided = none
        if rule.delta is not None and rule.loss_type != "rloo":
            inside = (coef_1 >= 1 - rule.epsilon_low) & (coef_1 <= 1 + rule.epsilon_high)
            two_sided = (coef_1 > rule.delta) & ~inside & (advantages < 0)
            coef_1 = torch.clamp(coef_1, max=rule.delta)  # TRL's metrics read the capped coef_1
        low = (coef_1 < 1 - rule.epsilon_low) & (advantages < 0)
        high = (coef_1 > 1 + rule.epsilon_high) & (advantages > 0)
        return ClipFlags(low=low, high=high, two_sided=two_sided if rule.delta is None else two_sided & ~low)
    if rule.loss_type == "cispo":
        return ClipFlags(low=none, high=(coef_1 > rule.epsilon_high) & (advantages > 0), two_sided=none)
    return ClipFlags(low=none, high=none, two_sided=none)


def point_classes(advantages: torch.Tensor, log_weights: torch.Tensor, flags: ClipFlags) -> torch.Tensor:
    """``uint8`` :class:`~ppg_core.plane.PointClass` ids of the shape of ``flags``: quadrants by
    ``A >= 0`` (right, the plane's convention) and the sign of ``d``, ``d == 0`` on the axis;
    a point TRL's rule clips is ``Q1_CLIPPED`` (``flags.high``) or ``Q3_CLIPPED`` (``flags.low``).
    a point delta's two-sided clip clips is ``Q2_CLIPPED`` (``flags.two_sided``)."""
    a = advantages.expand_as(flags.low) if advantages.shape != flags.low.shape else advantages
    d = log_weights.expand_as(flags.low) if log_weights.shape != flags.low.shape else log_weights
    right, up, down = a >= 0, d > 0, d < 0
    # torch.where on elementwise conditions, not masked assignment, which finds each mask's indexes first.
    axis = torch.full(flags.low.shape, PointClass.AXIS, dtype=torch.uint8, device=flags.low.device)
    left_half = torch.where(up, PointClass.Q2, torch.where(down, PointClass.Q3, axis))
    right_half = torch.where(up, PointClass.Q1, torch.where(down, PointClass.Q4, axis))
    classes = torch.where(right, right_half, left_half)
    classes = torch.where(flags.high, PointClass.Q1_CLIPPED, classes)
    classes = torch.where(flags.two_sided, PointClass.Q2_CLIPPED, classes)
    return torch.where(flags.low, PointClass.Q3_CLIPPED, classes)


@dataclass(frozen=True)
class ClipCounts:
    """A snapshot's clip counts over every point (not the subsample), and the means TRL logs."""

    points: int
    """The denominator: tokens under the mask at token level, completions at sequence level."""
    low: int
    high: int
    region: int
    """``low | high``, TRL's ``is_region_clipped``."""
    two_sided: int
    """Points delta's two-sided clip clips (no TRL metric of its own); 0 without delta."""
    low_mean: float
    high_mean: float
    region_mean: float
    """The means as one process's TRL computes them (float32 sum over float32 count)."""
    metric_names: tuple[str, ...] = ()

    def as_trl_metrics(self) -> dict[str, float]:
        """The values under TRL's own metric names, for the rule's loss type (empty for sapo, vespo)."""
        if self.metric_names == ("cispo_clip_ratio",):
            return {"cispo_clip_ratio": self.high_mean}
        means = {
            "clip_ratio/low_mean": self.low_mean,
            "clip_ratio/high_mean": self.high_mean,
            "clip_ratio/region_mean": self.region_mean,
        }
        return {name: means[name] for name in self.metric_names}


def trl_masked_means(flags: ClipFlags, mask: torch.Tensor | None) -> torch.Tensor:
    """``[8]`` float64 on the flags' device: the points, low, high, region and two-sided counts, then
    the ``low``, ``high`` and ``region`` means as ``global_masked_mean`` computes them on one process.

    TRL divides a float32 sum of 0/1 values by a float32 count: ``(x * mask).sum() /
    mask.sum().float()`` for ``[B, T]`` flags, ``x.sum() / B`` for ``[B, 1]`` (sequence level),
    RLOO's ``x.nanmean()`` for ``[B]``. Those sums are exact integers below 2^24 points, so the
    float32 quotient of the exact counts is TRL's value bit for bit.

    Args:
        flags: from :func:`clip_flags`. mask: ``[B, T]`` from :func:`loss_mask` (token level).
    """
    stacked = torch.stack([flags.low, flags.high, flags.low | flags.high, flags.two_sided])
    if stacked.dim() == 3 and stacked.shape[2] > 1:  # token level: [4, B, T]
        assert mask is not None
        weight = mask.bool()
        counts = torch.cat([weight.sum().reshape(1), (stacked & weight).sum(dim=(1, 2))])
    else:  # one point per completion: [4, B, 1] or [4, B]
        points = torch.full((1,), stacked.shape[1], dtype=torch.int64, device=stacked.device)
        counts = torch.cat([points, stacked.reshape(4, -1).sum(dim=1)])
    means = counts[1:4].float() / counts[0].float().clamp(min=1.0)
    return torch.cat([counts.double(), means.double()])


def class_entropy_sums(
    classes: torch.Tensor, entropies: torch.Tensor, mask: torch.Tensor, token_index: torch.Tensor | None = None
) -> torch.Tensor:
    """``[3, 8]`` float64: per class id (0..7), the points, the tokens and the sum of the tokens'
    entropies. A sequence-level point (``classes`` ``[B, 1]``) lends its class to its tokens.

    Args:
        classes: ``[B, T]`` or ``[B, 1]`` (``[B]`` for RLOO). entropies, mask: ``[B, T]``.
        token_index: ``[N]`` the flat indexes of the tokens under the mask, when the caller has them.
    """
    n = len(PointClass.NAMES) + 1
    rows, width = mask.shape
    index = torch.nonzero(mask.bool().reshape(-1)).squeeze(1) if token_index is None else token_index
    per_point = classes.reshape(rows, -1)
    if per_point.shape[1] == 1:  # one point per completion
        points = torch.bincount(per_point.reshape(-1).long(), minlength=n).double()
        token_classes = per_point.reshape(-1).long()[index // width]
    else:
        token_classes = per_point.reshape(-1).long()[index]
        points = torch.bincount(token_classes, minlength=n).double()
    tokens = torch.bincount(token_classes, minlength=n).double()
    sums = torch.bincount(token_classes, weights=entropies.detach().reshape(-1)[index].double(), minlength=n)
    return torch.stack([points, tokens, sums])
