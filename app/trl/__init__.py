"""TRL's GRPOTrainer (and RLOOTrainer) in the advantage-policy plane, in one line (docs/integrations.md)::

    import ppg_viz.trl

    trainer = GRPOTrainer(model=..., reward_funcs=..., args=GRPOConfig(...), train_dataset=...)
    ppg_viz.trl.watch(trainer, "runs/grpo")
    trainer.train()

Every completion token the loss sees is a point at ``(A, d)``: ``A`` the completion's
advantage as ``_compute_loss`` reads it from its inputs, ``d = log pi_theta - log pi_old`` the
per-token log-ratio exactly as ``_compute_loss`` computes it (same tensors, same operations,
same dtype). With ``importance_sampling_level="sequence"`` (GSPO) and in RLOOTrainer, whose
ratio is one per completion, a point is a completion. Each point's class follows TRL's own
rule (:func:`clip_flags`), so the clip counts of a snapshot equal TRL's own logged
``clip_ratio/low_mean``, ``high_mean`` and ``region_mean`` (tests/test_trl.py).

TRL runs no callback inside the loss, so :func:`watch` listens where the loss already calls
out, without a fork and without a copy of ``_compute_loss``; it wraps methods of *this
trainer instance* (instance attributes, removed when training ends, as ``ppg_viz.sb3`` does):

- ``_compute_loss(model, inputs)``: the inputs the loss reads (advantages, the completion
  mask, old log-probabilities when TRL computed them) and, after it returns, TRL's own
  metric values for the same call;
- ``_get_per_token_logps_and_entropies``, while ``_compute_loss`` runs: the per-token
  log-probabilities and entropies exactly as the loss gets them;
- ``_generate_and_score_completions`` and ``_calculate_rewards``: each completion's reward
  and group, and a row number (``inputs["ppg_viz_row"]``) that travels with the rows through
  TRL's shuffle, so a point keeps its completion's facts;
- ``compute_loss``: only to tell when a loss path bypasses ``_compute_loss``.

Training is untouched: the wrapped calls return TRL's own values, the hook reads tensors under
``torch.no_grad`` and draws from no random generator, so the same seed gives bit-identical
weights with and without it (tests/test_trl.py). Bad input costs one line on stderr
(``ppg-viz: ...``) and training goes on unrecorded.
The package: :mod:`.rule` (TRL's clip rule and the pure tensor functions), :mod:`.snapshot` (what a
sink gets), :mod:`.hook` (the wrapping, :class:`TrlWatch`), :mod:`.capture` (a snapshot from the
loss's tensors), :mod:`.process` (the default sink, a recording process of its own) and
:mod:`.recording` (what that process writes). Importing it loads torch and numpy; trl and
transformers load inside :func:`watch` only; rerun loads in the recording process only.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from ppg_core.settings import KeepSchedule

from .capture import tokenizer_of
from .hook import _METHODS, TESTED_TRL, PlaneWatchError, TrlWatch, _facts, _rule, _signature_problem, say
from .rule import (
    MIN_CLIP_LOSSES,
    ClipCounts,
    ClipFlags,
    TrlClipRule,
    class_entropy_sums,
    clip_flags,
    importance_log_weights,
    loss_mask,
    point_classes,
    rloo_log_ratio,
    token_log_ratio,
    trl_masked_means,
)
from .rule import Level as Level  # re-exported: the type of TokenSnapshot.level
from .snapshot import DEFAULT_MAX_POINTS, ON_POLICY_MESSAGE, ROW_KEY, Sink, TokenSnapshot, TrlRunFacts
from .snapshot import RLOO_ON_POLICY_MESSAGE as RLOO_ON_POLICY_MESSAGE  # re-exported beside ON_POLICY_MESSAGE

if TYPE_CHECKING:
    from .process import recording_sink


def watch(
    trainer: Any,
    out: str | Path,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    sink: Sink | None = None,
    plane_epochs: KeepSchedule | None = None,
) -> TrlWatch | None:
    """Record TRL's GRPOTrainer (or RLOOTrainer) in the advantage-policy plane: one line before ``train()``.

    Wraps methods of this trainer instance only (see the module's docstring); each
    ``_compute_loss`` call in training hands one :class:`TokenSnapshot` to ``sink``. When
    training ends (``on_train_end``) the methods are unwrapped and the sink closed.

    Args:
        trainer: a ``trl.GRPOTrainer`` or ``trl.RLOOTrainer`` (or a subclass), before ``train()``.
        out: the run folder (given to :func:`recording_sink` when ``sink`` is None).
        max_points: points kept per snapshot (an even subsample of the tokens beyond it, made on the
            tensors' device before the one copy off it); the counts and entropies cover every token.
            10^4..10^5 keeps a live view responsive; a step of 10^6 tokens is then subsampled.
        sink: receives each snapshot, on the training thread (keep it quick); default
            :func:`recording_sink`, which records in a process of its own (:mod:`.process`).
        plane_epochs: which generation batches keep their point clouds and token maps in run.rrd
            (``KeepSchedule(first_epochs, every_epochs)``; every scalar is always kept); None: the
            first 3 and every 50th, as ``ppg-viz train``'s default.

    Returns:
        The hook (``active`` while it records), or None where nothing could be wrapped; then one
        line on stderr says why, and training goes on unrecorded.
    """
    if max_points <= 0:
        raise ValueError(f"max_points must be positive, got {max_points}")
    try:
        import trl
        from transformers import TrainerCallback
        from trl import GRPOTrainer, RLOOTrainer
    except ImportError as error:
        say(f"TRL is not importable ({error}); install 'ppg-viz[trl]'; nothing is recorded, training goes on")
        return None
    kind: Literal["grpo", "rloo"]
    if isinstance(trainer, GRPOTrainer):
        kind = "grpo"
    elif isinstance(trainer, RLOOTrainer):
        kind = "rloo"
    else:
        say(
            f"watch() records trl.GRPOTrainer and trl.RLOOTrainer (their clipped ratio); got "
            f"{type(trainer).__module__}.{type(trainer).__name__}: nothing is recorded, training goes on"
        )
        return None
    version_note = f"TRL {trl.__version__} (tested: {TESTED_TRL})"
    if getattr(trainer.args, "use_liger_loss", False) or getattr(trainer, "use_liger_loss", False):
        say(
            f"use_liger_loss computes the loss in liger's fused kernel, which bypasses _compute_loss: "
            f"nothing is recorded, training goes on ({version_note})"
        )
        return None
    for name in _METHODS:
        problem = _signature_problem(trainer, name)
        if problem is not None:
            say(f"{problem} in {version_note}: the loss moved, nothing is recorded, training goes on")
            return None
    if any(name in vars(trainer) for name in _METHODS):
        say(
            f"this {type(trainer).__name__} is watched already (or has its own instance methods): "
            "nothing more is recorded, training goes on"
        )
        return None
    accelerator = trainer.accelerator
    if not accelerator.is_main_process:
        return None  # rank 0 records; the other ranks run untouched
    rule = _rule(trainer, kind)
    facts = _facts(trainer, kind, rule, max_points, plane_epochs)
    if sink is None:
        from .process import recording_sink

        sink = recording_sink(Path(out), facts, tokenizer_of(trainer))
    hook = TrlWatch(trainer, sink=sink, facts=facts)
    hook.wrap()

    class _CloseAtTrainEnd(TrainerCallback):  # type: ignore[misc]
        def on_train_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            hook.close()

    trainer.add_callback(_CloseAtTrainEnd())
    if hook.world_size > 1:
        say(f"recording rank 0's tokens of {hook.world_size} processes")
    return hook


def __getattr__(name: str) -> Any:
    """``ppg_viz.trl.recording_sink``, loaded on first use."""
    if name == "recording_sink":
        from .process import recording_sink

        return recording_sink
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DEFAULT_MAX_POINTS",
    "MIN_CLIP_LOSSES",
    "ON_POLICY_MESSAGE",
    "ROW_KEY",
    "TESTED_TRL",
    "ClipCounts",
    "ClipFlags",
    "PlaneWatchError",
    "Sink",
    "TokenSnapshot",
    "TrlClipRule",
    "TrlRunFacts",
    "TrlWatch",
    "class_entropy_sums",
    "clip_flags",
    "importance_log_weights",
    "loss_mask",
    "point_classes",
    "recording_sink",
    "rloo_log_ratio",
    "token_log_ratio",
    "trl_masked_means",
    "watch",
]
