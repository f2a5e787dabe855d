"""TRL's snapshots as a run of the one run contract: ``config.json``, ``progress.csv`` and
``events.jsonl`` through :class:`ppg_core.run_files.RunFiles`, ``run.rrd`` through the
trainer's own recorder, the run's :class:`ppg_core.records.Producer` said once at its start.
:func:`create_run_folder` runs at ``watch()``, :class:`TrlRecording` in the recording's own
process (:mod:`.process`).

What the records hold (docs/recording.md, "A TRL run"):

- a roll-out (``epoch``) is a generation batch; a snapshot is one ``_compute_loss`` call (a
  micro-batch), its ``pass`` TRL's iteration over the batch (``num_iterations``), its
  ``minibatch`` TRL's micro-step; ``env_steps`` counts the completions generated so far;
- a point is a completion token (a completion at sequence level) at (A, d) as the loss
  computed them, classed under TRL's own rule (:data:`ppg_core.plane.RATIO_CLIP`'s lines, A > 0
  strictly for the high clip, delta's two-sided clip as ``Q2 clipped``);
- the counts are over every token, the points at most ``max_points`` of them (an even
  subsample, said on the plane); the objective and the KL estimators are over the points drawn;
- ``counts/clip_upper``, ``counts/clip_lower`` and ``counts/clip_region`` equal TRL's logged
  ``clip_ratio/high_mean``, ``low_mean`` and ``region_mean`` times the tokens
  (tests/test_trl.py); ``entropy/<class>`` is the mean entropy of the tokens of each class.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppg_core.diagnostics import snapshot_statistics
from ppg_core.plane import PlaneCounts, PointClass
from ppg_core.progress_tables import TOKEN_TABLE
from ppg_core.records import (
    EpochBatch,
    EventRecord,
    IterationRecord,
    Producer,
    RunInfo,
    TokenRolloutRecord,
    frozen_array,
)
from ppg_core.run_files import RunFiles, RunFolderError
from ppg_core.settings import Settings

from ..rerun.recorder import PlaneBudget, RerunRecorder
from ..rerun.snapshots import set_snapshot_time
from .rule import TrlClipRule
from .snapshot import TokenSnapshot, TrlRunFacts
from .token_map import log_not_kept, log_token_map, log_token_map_frame

CLASS_PATHS = {class_id: name.lower().replace(" ", "_") for class_id, name in PointClass.NAMES.items()}
"""``entropy/<class>``'s names: ``q1``, ``q1_clipped``, ..., ``on_axis``."""


def run_settings(rule: TrlClipRule) -> tuple[str, Settings]:
    """The plane's rule and settings for a TRL loss type: TRL's own lines in d where its loss
    clips (``ratio``), none where it does not (sapo, vespo: docs/integrations.md's table)."""
    if not math.isfinite(rule.upper_line) and not math.isfinite(rule.lower_line):
        return "none", Settings(clip_ratio=min(rule.epsilon_low, 0.99), target_kl=None)
    upper = rule.upper_line if math.isfinite(rule.upper_line) else math.inf
    lower = rule.lower_line if math.isfinite(rule.lower_line) else -math.inf
    return "ratio", Settings(upper=upper, lower=lower, clip_ratio=min(rule.epsilon_low, 0.99), target_kl=None)


def run_contract(facts: TrlRunFacts) -> tuple[Producer, Settings, dict[str, Any]]:
    """The run's producer, plane settings and ``config.json``: what the run folder and run.rrd say once."""
    rule_name, settings = run_settings(facts.rule)
    producer = Producer(
        name="trl",
        version=facts.versions.get("trl", "unknown"),
        clip_rule=rule_name,
        points="tokens",
        iteration=f"one micro-batch's _compute_loss in {facts.library} (loss {facts.rule.loss_type})",
        advantage_normalisation="per group of completions of one prompt (TRL's scale_rewards)",
    )
    config: dict[str, Any] = {
        "source": "trl",
        "source_version": producer.version,
        "trainer": facts.library,
        "points": "tokens",
        "points_meaning": producer.points_meaning,
        "rule": rule_name,
        "upper_line": settings.upper,
        "lower_line": settings.lower,
        "delta_line": facts.rule.delta_line,
        "max_points": facts.max_points,
        "plane_epochs": dataclasses.asdict(plane_budget(facts).epochs),
        "seed": facts.seed,
        **facts.config,
    }
    return producer, settings, config


def plane_budget(facts: TrlRunFacts) -> PlaneBudget:
    """Which generation batches keep their clouds (``watch(plane_epochs=...)``), and the points a snapshot keeps."""
    if facts.plane_epochs is None:
        return PlaneBudget(max_points=facts.max_points)
    return PlaneBudget(epochs=facts.plane_epochs, max_points=facts.max_points)


def create_run_folder(out: Path, facts: TrlRunFacts) -> None:
    """The new run folder with its ``config.json`` and ``progress.csv`` header, at :func:`~ppg_viz.trl.watch`
    (so a folder that exists or cannot be written is one line there); :class:`TrlRecording` fills it."""
    if out.exists():
        raise RunFolderError(f"{out} exists: give a new folder (a run is never overwritten)", errno_code=None)
    RunFiles.create_folder(out, run_contract(facts)[2], TOKEN_TABLE)


class TrlRecording:
    """Snapshots into a run folder :func:`create_run_folder` made: ``progress.csv`` and ``events.jsonl``
    rows, and ``run.rrd`` through the trainer's recorder. It runs in the recording's own process
    (:mod:`.process`), one snapshot after another."""

    def __init__(self, out: Path, facts: TrlRunFacts) -> None:
        self.producer, self.settings, config = run_contract(facts)
        self.rule = facts.rule
        self.files = RunFiles(out, TOKEN_TABLE)
        # Many short generation batches: their epoch scalars flushed at most every 2 s, as columns.
        self.recorder = RerunRecorder(out / "run.rrd", budget=plane_budget(facts), epoch_flush_secs=2.0)
        self.recorder.on_run_start(
            RunInfo(
                config=config, producer=self.producer, env_id=facts.library, start_epoch=0, run_dir=str(out),
                versions=dict(facts.versions), settings=self.settings,
            )
        )  # fmt: skip
        if self.recorder.recording is not None:
            log_token_map_frame(self.recorder.recording)
        self.update = 0
        self.completions = 0
        self._batch: list[TokenSnapshot] = []
        self._rewards: dict[int, tuple[float, int]] = {}
        """The current generation's completions seen: reward and length, by completion number."""
        self._said_on_policy = False
        """The on-policy case goes to run/events once (the plane's label says it on every snapshot)."""
        self._said_rank_zero = False
        """So does a multi-process run's: its points are rank 0's tokens."""
        self._started = time.monotonic()
        self.closed = False

    def take(self, snapshot: TokenSnapshot) -> None:
        """One snapshot: its record to run.rrd; the generation before it ended when this one is another's."""
        if self._batch and snapshot.generation != self._batch[-1].generation:
            self._end_generation()
        self._batch.append(snapshot)
        for completion, reward, length in zip(
            snapshot.completion_index.tolist(), snapshot.reward.tolist(), snapshot.completion_length.tolist(),
            strict=True,
        ):  # fmt: skip
            self._rewards[completion] = (reward, length)
        self.completions = max(self.completions, int(snapshot.completion_index.max(initial=-1)) + 1)
        if snapshot.on_policy and not self._said_on_policy:  # why, and how to get off it: once, in run/events
            self._said_on_policy = True
            self._event(snapshot, "on_policy", snapshot.message)
        if snapshot.world_size > 1 and not self._said_rank_zero:
            self._said_rank_zero = True
            self._event(snapshot, "rank_zero", rank_zero_words(snapshot.world_size))
        record = self._record(snapshot)
        self.recorder.on_iteration(record)
        self._token_map(snapshot, record)

    def _token_map(self, snapshot: TokenSnapshot, record: IterationRecord) -> None:
        """The snapshot's completions token by token (:mod:`.token_map`), for the batches whose clouds are kept."""
        stream = self.recorder.recording
        if stream is None:
            return
        schedule = self.recorder.budget.epochs
        kept = schedule.keeps(snapshot.generation)
        if not kept and len(self._batch) > 1:
            return  # said at the batch's first snapshot
        set_snapshot_time(
            stream, update=record.update, epoch=record.epoch, iteration=record.iteration, env_steps=record.env_steps
        )
        if kept:
            log_token_map(stream, snapshot)
        else:
            log_not_kept(stream, snapshot.generation, schedule)

    def _record(self, snapshot: TokenSnapshot) -> IterationRecord:
        advantages = torch.tensor(snapshot.advantages, dtype=torch.float32)
        d = torch.tensor(snapshot.log_ratio, dtype=torch.float32)
        ratio = torch.exp(d.double())
        if snapshot.rule.has_min_clip:  # the loss's clipped surrogate at the drawn points
            low, high = 1 - snapshot.rule.epsilon_low, 1 + snapshot.rule.epsilon_high
            terms = torch.minimum(ratio * advantages.double(), torch.clamp(ratio, low, high) * advantages.double())
        else:
            terms = ratio * advantages.double()
        tokens = sum(snapshot.class_tokens.values())
        entropy_sum = sum(
            snapshot.class_entropy[key] * snapshot.class_tokens.get(key, 0) for key in snapshot.class_entropy
        )
        statistics = snapshot_statistics(
            advantages=advantages, log_ratio=d, terms=terms, settings=self.settings, kl_exact=math.nan,
            kl_exact_reverse=math.nan, entropy=entropy_sum / tokens if tokens else math.nan,
        )  # fmt: skip
        statistics = dataclasses.replace(statistics, counts=whole_counts(snapshot))
        batch = EpochBatch(
            epoch=snapshot.generation,
            advantages=frozen_array(np.asarray(snapshot.advantages, np.float32)),
            env_index=frozen_array(np.asarray(snapshot.group_index, np.int32)),
            step_index=frozen_array(np.asarray(snapshot.position_in_completion, np.int32)),
            episode_index=frozen_array(np.asarray(snapshot.completion_index, np.int64)),
            facts=token_facts(snapshot),
        )
        record = IterationRecord(
            update=self.update,
            epoch=snapshot.generation,
            iteration=len(self._batch) - 1,
            env_steps=self.completions,
            batch=batch,
            log_ratio=frozen_array(np.asarray(snapshot.log_ratio, np.float32)),
            stats=statistics,
            early_stop=False,
            final=False,
            settings=self.settings,
            pass_index=snapshot.iteration,
            minibatch=snapshot.micro_step,
            class_ids=frozen_array(np.asarray(snapshot.class_ids, np.uint8)),
            note=plane_note(snapshot),
            producer_scalars=token_scalars(snapshot),
        )
        self.update += 1
        return record

    def _end_generation(self) -> None:
        batch, self._batch = self._batch, []
        rewards, self._rewards = self._rewards, {}
        tokens = sum(snapshot.counts.points for snapshot in batch)
        record = TokenRolloutRecord(
            epoch=batch[-1].generation,
            env_steps=self.completions,
            last_update=self.update - 1,
            episode_returns=frozen_array(np.array([reward for reward, _ in rewards.values()], np.float64)),
            episode_lengths=frozen_array(np.array([length for _, length in rewards.values()], np.float64)),
            stop_iteration=len(batch),
            wall_secs=time.monotonic() - self._started,
            passes=max(snapshot.iteration for snapshot in batch) + 1,
            tokens=tokens,
            clipped_low_fraction=sum(snapshot.counts.low for snapshot in batch) / tokens if tokens else math.nan,
            clipped_high_fraction=sum(snapshot.counts.high for snapshot in batch) / tokens if tokens else math.nan,
            on_policy=all(snapshot.on_policy for snapshot in batch),
        )
        self.files.append_epoch(record)
        self.recorder.on_epoch(record)

    def _event(self, snapshot: TokenSnapshot, kind: Any, message: str) -> None:
        event = EventRecord(self.update, snapshot.generation, len(self._batch) - 1, kind, message)
        self.files.append_event(event)
        self.recorder.on_event(event)

    def abandon(self) -> None:
        """After a failed write: run.rrd ended as it is (no more records: the files keep what came before)."""
        self.closed = True
        self.recorder.on_run_end()

    def close(self) -> None:
        """The last generation's record, and the file compacted for replay."""
        if self.closed:
            return
        self.closed = True
        try:
            if self._batch:
                self._end_generation()
        finally:
            self.recorder.on_run_end()


ON_POLICY_NOTE = "on-policy: d = 0 on every token, the clip cannot act"
"""The plane's label of an on-policy snapshot (its events say why, and how to get off-policy steps)."""


def plane_note(snapshot: TokenSnapshot) -> str:
    """What the plane's label adds to the snapshot's name: that it is on-policy, or how much of it is
    drawn; and, in a multi-process run, that its points are rank 0's."""
    parts = []
    if snapshot.on_policy:
        parts.append(ON_POLICY_NOTE)
    elif snapshot.subsampled:
        parts.append(f"{snapshot.advantages.size:,} of {snapshot.total_points:,} tokens drawn (an even subsample)")
    if snapshot.world_size > 1:
        parts.append(f"rank 0's tokens of {snapshot.world_size} processes")
    return "; ".join(parts)


def rank_zero_words(world_size: int) -> str:
    """What a multi-process run's events say once: whose tokens the plane draws, and what the counts are over."""
    return (
        f"rank 0's tokens of {world_size} processes: the points, counts and entropies are rank 0's micro-batches; "
        "TRL's logged clip ratios are reduced over every rank"
    )


def whole_counts(snapshot: TokenSnapshot) -> PlaneCounts:
    """The snapshot's counts over every point, not the subsample: quadrants from the classes,
    and the run's one clip (TRL's high and low) as both its PPO and PPG fields (:data:`ppg_core.plane.RATIO_CLIP`)."""
    points = snapshot.class_points

    def of(*classes: int) -> int:
        return sum(points.get(class_id, 0) for class_id in classes)

    return PlaneCounts(
        q1=of(PointClass.Q1, PointClass.Q1_CLIPPED),
        q2=of(PointClass.Q2, PointClass.Q2_CLIPPED),
        q3=of(PointClass.Q3, PointClass.Q3_CLIPPED),
        q4=of(PointClass.Q4),
        axis=of(PointClass.AXIS),
        ppg_clip_upper=snapshot.counts.high,
        ppg_clip_lower=snapshot.counts.low,
        ppo_clip_upper=snapshot.counts.high,
        ppo_clip_lower=snapshot.counts.low,
    )


def token_facts(snapshot: TokenSnapshot) -> dict[str, np.ndarray]:
    """What a selected point shows: its text, where it is in its completion, and its completion's
    reward and group (plus the advantage, which every run shows)."""
    return {
        "token": np.asarray(snapshot.token_text, dtype=str),
        "position": np.asarray(snapshot.position_in_completion, np.int32),
        "completion": np.asarray(snapshot.completion_index, np.int64),
        "completion_length": np.asarray(snapshot.completion_length, np.int32),
        "reward": np.asarray(snapshot.reward, np.float32),
        "group": np.asarray(snapshot.group_index, np.int64),
        "entropy": np.asarray(snapshot.entropy, np.float32),
    }


def token_scalars(snapshot: TokenSnapshot) -> dict[str, float]:
    """A TRL snapshot's own scalars: the clip counts over every token, TRL's logged means beside
    ours, the tokens and the mean entropy of each class's tokens."""
    counts = snapshot.counts
    values = {
        "counts/points": float(counts.points),
        "counts/clip_region": float(counts.region),
        "counts/clip_two_sided": float(counts.two_sided),
        **{f"trl/{name}": value for name, value in counts.as_trl_metrics().items()},
        **{f"trl/logged/{name}": float(value) for name, value in snapshot.trl_logged.items() if "clip" in name},
    }
    for class_id, entropy in snapshot.class_entropy.items():
        values[f"entropy/{CLASS_PATHS[class_id]}"] = float(entropy)
    return values


__all__ = ["TrlRecording", "create_run_folder", "run_contract", "run_settings"]
