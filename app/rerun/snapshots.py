"""A run's plane snapshots as rerun columns: their scalars, their point clouds and the plane's label.

docs/recording.md names every path written here. The recorder (:mod:`ppg_viz.rerun.recorder`)
batches snapshots and hands them to these functions, a few ``send_columns`` per batch
instead of a few calls per scalar.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from ppg_core.plane import ClipRule, classify_points, even_subsample
from ppg_core.records import IterationRecord, Producer

from .plane import label_points
from .streams import Stream

LIVE_POINTS = 1000
"""The live view's cloud of a snapshot whose epoch run.rrd keeps no cloud of: an even
subsample of this many points, so that the live plane always shows the epoch being trained
(every snapshot, at 1/4 of a 4000-sample epoch's points) and the rerun server's memory
stays small."""


def snapshot_scalars(record: IterationRecord, rule: ClipRule) -> dict[str, float]:
    """Every scalar entity of one snapshot, each path written beside the value it holds.

    ``rule`` is the run's own clip rule, whose clipped counts are ``counts/clip_*``. The
    early-stop target is drawn beside the KL estimators (NaN: no early stop). A producer's own
    scalars (``record.producer_scalars``) follow.
    """
    stats, counts = record.stats, record.stats.counts
    clip_upper, clip_lower = counts.clipped(rule)
    target_kl = record.settings.target_kl
    return {
        "objective/pos": stats.objective_pos,
        "objective/neg": stats.objective_neg,
        "objective/all": stats.objective,
        "kl/k1": stats.kl_k1,
        "kl/k3": stats.kl_k3,
        "kl/mean_d": stats.mean_d,
        "kl/exact": stats.kl_exact,
        "kl/exact_reverse": stats.kl_exact_reverse,
        "kl/target": math.nan if target_kl is None else target_kl,
        "entropy": stats.entropy,
        "counts/q1": counts.q1,
        "counts/q2": counts.q2,
        "counts/q3": counts.q3,
        "counts/q4": counts.q4,
        "counts/axis": counts.axis,
        "counts/clip_upper": clip_upper,
        "counts/clip_lower": clip_lower,
        **(record.producer_scalars or {}),
    }


def snapshot_label(record: IterationRecord, producer: Producer, *, shown: int) -> str:
    """What the plane says of the cloud it draws: which snapshot, and how much of it."""
    total = int(record.log_ratio.shape[0])
    if producer.points == "iteration":
        text = f"epoch {record.epoch}, iteration {record.iteration}"
    elif producer.points == "tokens":
        text = f"generation {record.epoch}, pass {(record.pass_index or 0) + 1}, step {record.minibatch}"
        if not record.note:
            text += ": tokens as the loss saw them"
    elif producer.points == "loss":
        text = f"roll-out {record.epoch}, pass {(record.pass_index or 0) + 1}: as the loss saw them"
    else:
        text = f"roll-out {record.epoch}, after {record.minibatch} steps: the whole roll-out re-evaluated"
    if shown < total:
        text += f" ({shown} of {total} points)"
    return f"{text}\n{record.note}" if record.note else text


def time_columns(records: list[IterationRecord], producer: Producer) -> list[rr.TimeColumn]:
    """The snapshot timelines of a batch of records, for ``send_columns``: the four of every
    run, and ``pass`` and ``minibatch`` for a minibatch loop (schema 3 on)."""
    columns = [
        rr.TimeColumn(name, sequence=[getattr(record, name) for record in records])
        for name in ("update", "epoch", "iteration", "env_steps")
    ]
    if producer.minibatch_loop:
        columns.append(rr.TimeColumn("pass", sequence=[record.pass_index or 0 for record in records]))
        columns.append(rr.TimeColumn("minibatch", sequence=[record.minibatch or 0 for record in records]))
    return columns


def set_snapshot_time(stream: Stream, *, update: int, epoch: int, iteration: int, env_steps: int) -> None:
    stream.set_time("update", sequence=update)
    stream.set_time("epoch", sequence=epoch)
    stream.set_time("iteration", sequence=iteration)
    stream.set_time("env_steps", sequence=env_steps)


def send_scalars(streams: list[Stream], records: list[IterationRecord], producer: Producer, rule: ClipRule) -> None:
    """Every scalar of a batch of snapshots, one column per path."""
    columns: dict[str, tuple[list[int], list[float]]] = {}
    for row, record in enumerate(records):
        for path, value in snapshot_scalars(record, rule).items():
            rows, values = columns.setdefault(path, ([], []))
            rows.append(row)
            values.append(float(value))
    every = time_columns(records, producer)
    for path, (rows, values) in columns.items():
        # A path that not every snapshot has (a producer's per-class entropy) gets its own times.
        times = every if len(rows) == len(records) else time_columns([records[row] for row in rows], producer)
        for stream in streams:
            stream.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=values))


class PointsSender:
    """Sends snapshots' clouds (``plane/points``, ``plane/label``), and each roll-out's per-point
    facts once per stream (the same for all its snapshots)."""

    def __init__(self, producer: Producer, rule: ClipRule, max_points: int | None) -> None:
        self.producer, self.rule, self.max_points = producer, rule, max_points
        self._facts_sent: dict[int, tuple[int, int]] = {}
        """The batch (epoch, id) whose per-point facts each stream (by id) was sent last."""

    def forget(self, stream: Stream) -> None:
        """A new stream in the place of one that broke: it holds no facts yet."""
        self._facts_sent.pop(id(stream), None)

    def send(self, stream: Stream, records: list[IterationRecord], limit: int | None = None) -> None:
        # The trainer's epochs share one batch; a minibatch loop has one per pass.
        first, start = records[0], 0
        for end in range(1, len(records) + 1):
            if end == len(records) or records[end].batch is not first.batch:
                self._send_batch(stream, records[start:end], limit)
                if end < len(records):
                    first, start = records[end], end

    def _subsample(self, count: int, limit: int | None) -> np.ndarray | None:
        limits = [value for value in (self.max_points, limit) if value is not None]
        return even_subsample(count, min(limits)) if limits else None

    def _send_batch(self, stream: Stream, records: list[IterationRecord], limit: int | None) -> None:
        batch = records[0].batch
        chosen = self._subsample(batch.advantages.shape[0], limit)
        pick = (lambda array: array) if chosen is None else (lambda array: array[chosen])
        advantages = pick(batch.advantages)
        positions, class_ids, lengths = [], [], []
        for record in records:
            upper, lower = self.rule.thresholds(record.settings)
            d = pick(record.log_ratio)
            positions.append(np.stack([advantages, d], axis=1))
            classes = (
                pick(record.class_ids)
                if record.class_ids is not None  # the producer's loss decided them
                else classify_points(advantages, d, upper_line=upper, lower_line=lower)
            )
            class_ids.append(classes.astype(np.uint16))
            lengths.append(d.shape[0])
        times = time_columns(records, self.producer)
        points = rr.Points2D.columns(
            positions=np.concatenate(positions), class_ids=np.concatenate(class_ids)
        ).partition(lengths)
        # One radius per snapshot: rerun repeats the last radius over all the points.
        radii = rr.Points2D.columns(radii=np.full(len(lengths), -1.6, np.float32))
        # Nothing else per point and snapshot: d is the position's y and r = exp(d) (schema 4 dropped
        # the two named copies, 8 of a point's 18 bytes; read_run gives both).
        stream.send_columns("plane/points", indexes=times, columns=[*points, *radii])
        labels = [
            snapshot_label(record, self.producer, shown=length) for record, length in zip(records, lengths, strict=True)
        ]
        stream.send_columns("plane/label", indexes=times, columns=rr.Points2D.columns(**label_points(labels)))
        if self._facts_sent.get(id(stream)) != (batch.epoch, id(batch)):
            self._facts_sent[id(stream)] = (batch.epoch, id(batch))
            first = records[0]
            set_snapshot_time(
                stream, update=first.update, epoch=first.epoch, iteration=first.iteration, env_steps=first.env_steps
            )
            facts = (
                {name: pick(values) for name, values in batch.facts.items()}
                if batch.facts is not None
                else {"rollout_step": pick(batch.step_index), "env": pick(batch.env_index), "episode": pick(batch.episode_index)}
            )
            stream.log("plane/points", rr.AnyValues(**facts, advantage=advantages))
