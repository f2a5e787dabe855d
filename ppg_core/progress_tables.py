"""Every producer's ``progress.csv``, declared in one place: its columns and how a roll-out's
record fills a row (docs/recording.md, "The run folder", lists them).

A row is written by :meth:`ppg_core.run_files.RunFiles.append_epoch`, whole or not at all.
Numbers are written as :func:`cell` writes them (``repr`` of the float, ``nan`` where a value
is missing), so the same seed, ``--num-envs`` and machine give a byte-identical file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppg_core.records import EpochRecord, MinibatchRolloutRecord, TokenRolloutRecord

TRAINER_COLUMNS = (
    "Epoch",
    "AverageEpRet",
    "StdEpRet",
    "MaxEpRet",
    "MinEpRet",
    "EpLen",
    "Episodes",
    "TotalEnvInteracts",
    "LossPi",
    "DeltaLossPi",
    "LossV",
    "DeltaLossV",
    "Entropy",
    "KL",
    "KLExact",
    "ClipFrac",
    "StopIter",
    "EarlyStopped",
    "PolicyStd",
    "ExplainedVariance",
)
"""ppg-viz's trainer: Spinning Up's columns plus ours (``ClipFrac``: the fraction the run's rule clips)."""

TIMING_COLUMNS = ("Epoch", "Time", "EpochSecs", "StepsPerSecond", "RolloutSecs", "UpdateSecs", "PolicySecs", "ValueSecs")
"""The trainer's ``timing.csv``: the wall-clock columns, kept out of progress.csv so that it is reproducible."""

MINIBATCH_COLUMNS = (
    "epoch",
    "env_steps",
    "episodes",
    "return_mean",
    "return_min",
    "return_max",
    "gradient_steps",
    "passes",
    "outside_band_fraction",
    "max_abs_d_first_step",
)
"""A minibatch loop told through ppg_viz.api (SB3, CleanRL): ``outside_band_fraction`` is
``|r - 1| > eps`` over every step's samples (SB3's ``clip_fraction``), not the fraction clipped."""


TOKEN_COLUMNS = (
    "epoch",
    "completions",
    "reward_mean",
    "reward_min",
    "reward_max",
    "completion_length",
    "gradient_steps",
    "passes",
    "tokens",
    "clipped_low_fraction",
    "clipped_high_fraction",
    "on_policy",
)
"""An LLM trainer's generation batches told through ppg_viz.trl (TRL's GRPO): one row per batch."""


def cell(value: float | int | bool) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int):
        return str(value)
    return "nan" if math.isnan(value) else repr(float(value) + 0.0)  # + 0.0: no "-0.0"


def trainer_row(record: EpochRecord) -> list[str]:
    returns, lengths = record.episode_returns, record.episode_lengths
    has_episodes = returns.size > 0
    nan = float("nan")
    values: list[float | int | bool] = [
        record.epoch,
        float(returns.mean()) if has_episodes else nan,
        float(returns.std()) if has_episodes else nan,
        float(returns.max()) if has_episodes else nan,
        float(returns.min()) if has_episodes else nan,
        float(lengths.mean()) if has_episodes else nan,
        int(returns.size),
        record.env_steps,
        -record.objective_before,
        -(record.objective_after - record.objective_before),
        record.value_loss_before,
        record.value_loss_after - record.value_loss_before,
        record.entropy,
        record.kl_k1,
        record.kl_exact,
        record.clipped_fraction,
        record.stop_iteration,
        record.early_stopped,
        record.policy_std,
        record.explained_variance,
    ]
    return [cell(value) for value in values]


def timing_row(record: EpochRecord) -> list[str]:
    times = (record.wall_secs, record.epoch_secs, record.steps_per_second, record.rollout_secs, record.update_secs)
    return [str(record.epoch), *map(cell, (*times, record.policy_secs, record.value_secs))]


def mean_min_max(values: np.ndarray) -> list[float]:
    """``[mean, min, max]`` of a roll-out's episode values, NaN each when it has none."""
    if values.size == 0:
        return [math.nan] * 3
    return [float(values.mean()), float(values.min()), float(values.max())]


def minibatch_row(record: MinibatchRolloutRecord) -> list[str]:
    returns = record.episode_returns
    values: list[float | int] = [
        record.epoch,
        record.env_steps,
        int(returns.size),
        *mean_min_max(returns),
        record.stop_iteration,
        record.passes,
        record.outside_band_fraction,
        record.max_abs_d_first_step,
    ]
    return [cell(value) for value in values]


def token_row(record: TokenRolloutRecord) -> list[str]:
    rewards, lengths = record.episode_returns, record.episode_lengths
    values: list[float | int | bool] = [
        record.epoch,
        int(rewards.size),
        *mean_min_max(rewards),
        float(lengths.mean()) if lengths.size else math.nan,
        record.stop_iteration,
        record.passes,
        record.tokens,
        record.clipped_low_fraction,
        record.clipped_high_fraction,
        record.on_policy,
    ]
    return [cell(value) for value in values]


@dataclass(frozen=True)
class ProgressTable:
    """One producer's per-epoch files: progress.csv's columns and rows, and timing.csv's if it has one."""

    columns: tuple[str, ...]
    row: Callable[[Any], list[str]]
    """``record -> cells`` of the producer's roll-out record."""
    timing_columns: tuple[str, ...] | None = None
    timing_row: Callable[[Any], list[str]] | None = None


TRAINER_TABLE = ProgressTable(TRAINER_COLUMNS, trainer_row, TIMING_COLUMNS, timing_row)
MINIBATCH_TABLE = ProgressTable(MINIBATCH_COLUMNS, minibatch_row)
TOKEN_TABLE = ProgressTable(TOKEN_COLUMNS, token_row)
