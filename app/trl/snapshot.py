"""What :func:`~ppg_viz.trl.watch` hands a sink: one :class:`TokenSnapshot` per ``_compute_loss`` call,
and the :class:`TrlRunFacts` a recording of the run needs once.

These are plain frozen records of numpy arrays and numbers, so a sink (the recorder in
:mod:`.recording`, a test's list) reads them without torch tensors or the trainer.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np

from ppg_core.settings import KeepSchedule

from .rule import ClipCounts, Level, TrlClipRule

DEFAULT_MAX_POINTS: Final = 20_000
"""Points kept per snapshot by default: an even subsample of the tokens beyond it."""

ROW_KEY: Final = "ppg_viz_row"
"""The inputs key that carries each row's number through TRL's shuffle and split."""

Sink = Callable[["TokenSnapshot"], None]
"""Where snapshots go. A sink with a ``close()`` method is closed when training ends."""


ON_POLICY_MESSAGE: Final = (
    "on-policy: TRL computed no old log-probabilities (num_iterations=1 and every generation batch is used "
    "within one optimizer step), so pi_old is pi_theta itself: d = 0 for every token, every point lies on the "
    "axis and the clip cannot act. For off-policy steps set num_iterations > 1, or steps_per_generation > "
    "gradient_accumulation_steps so that one generation batch spans several optimizer steps."
)
"""What the view says when ``_compute_loss`` used ``per_token_logps.detach()`` as pi_old."""

RLOO_ON_POLICY_MESSAGE: Final = (
    "on-policy: num_iterations=1 and every generation batch is used within one optimizer step, so pi_old is "
    "pi_theta itself (RLOOTrainer recomputes it in a no-grad pass): d = 0 up to float rounding, every point "
    "lies on the axis and the clip cannot act. For off-policy steps set num_iterations > 1, or "
    "steps_per_generation > gradient_accumulation_steps."
)


@dataclass(frozen=True)
class TokenSnapshot:
    """One ``_compute_loss`` call (one micro-batch) in the plane: its points, as the loss saw them.

    Per-point arrays are read-only ``[K]`` numpy arrays, ``K <= max_points`` (an even subsample
    of ``total_points`` in row-major token order); the counts and the per-class entropies are
    over every point, not the subsample.
    """

    step: int
    """The optimizer step this micro-batch's gradient goes into: the ``step`` of TRL's log line."""
    micro_step: int
    """TRL's micro-step counter (``trainer._step``), 0-based over the run."""
    iteration: int
    """Which of ``num_iterations`` passes over the generation batch (0-based; GRPO's mu)."""
    generation: int
    """Which generation batch the rows come from (0-based over the run)."""
    level: Level
    """``"token"``: a point is a completion token; ``"sequence"``: a point is a completion."""
    rule: TrlClipRule
    on_policy: bool
    """pi_old is pi_theta: d is 0 for every point (see ``message``)."""
    message: str
    """What the view says in words: the on-policy case, rank-0 recording, the subsample; "" when nothing."""
    rank: int
    world_size: int
    """Multi-process runs record rank 0's tokens only (``message`` says so)."""
    total_points: int
    """Points before the subsample: tokens under the mask (token level) or completions (sequence level)."""
    advantages: np.ndarray
    """``[K]`` float32: A as the loss read it (``inputs["advantages"]``)."""
    log_ratio: np.ndarray
    """``[K]`` float32: d, TRL's per-token ``log_ratio`` (the sequence's log-weight at sequence level)."""
    class_ids: np.ndarray
    """``[K]`` uint8 :class:`~ppg_core.plane.PointClass` ids under TRL's rule."""
    two_sided_clipped: np.ndarray
    """``[K]`` bool: clipped by delta's two-sided clip (class ``Q2 clipped``)."""
    entropy: np.ndarray
    """``[K]`` float32: the token's entropy (TRL's); a completion's mean token entropy at sequence level."""
    token_id: np.ndarray
    """``[K]`` int64: the token's id; -1 at sequence level."""
    token_text: np.ndarray
    """``[K]`` str: the token's text; the completion's text at sequence level."""
    position_in_completion: np.ndarray
    """``[K]`` int32: the token's 0-based position in its completion; -1 at sequence level."""
    completion_length: np.ndarray
    """``[K]`` int32: tokens of the completion under the mask."""
    completion_index: np.ndarray
    """``[K]`` int64: the completion's number, unique over the run (generation batches in order)."""
    group_index: np.ndarray
    """``[K]`` int64: the completion's group (its prompt's ``num_generations`` completions), unique over the run."""
    reward: np.ndarray
    """``[K]`` float32: the completion's reward (the weighted sum of the reward functions; NaN if unscorable)."""
    counts: ClipCounts
    class_points: Mapping[int, int]
    """Points per class id, over every point (classes with none are absent)."""
    class_tokens: Mapping[int, int]
    """Tokens per class id (a completion's tokens share its class at sequence level)."""
    class_entropy: Mapping[int, float]
    """Mean entropy of the tokens of each class id (classes with no tokens are absent)."""
    trl_logged: Mapping[str, float] = field(default_factory=dict)
    """TRL's own metric values appended by this very ``_compute_loss`` call (``trainer._metrics``)."""

    @property
    def subsampled(self) -> bool:
        """The points are an even subsample of ``total_points``."""
        return len(self.advantages) < self.total_points


@dataclass(frozen=True)
class TrlRunFacts:
    """What a recording of the run needs to say about it, read once when :func:`watch` starts."""

    library: str
    """``"trl.GRPOTrainer"`` or ``"trl.RLOOTrainer"``."""
    versions: Mapping[str, str]
    rule: TrlClipRule
    config: Mapping[str, Any]
    """GRPOConfig's fields that shape the plane (num_iterations, steps_per_generation, ...)."""
    seed: int
    max_points: int
    plane_epochs: KeepSchedule | None = None
    """Which generation batches keep their clouds and token maps in run.rrd; None: the recorder's
    default (the first 3, every 50th)."""

    @property
    def kind(self) -> Literal["grpo", "rloo"]:
        """Which trainer's loss the calls come from."""
        return "rloo" if self.library == "trl.RLOOTrainer" else "grpo"
