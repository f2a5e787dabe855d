"""The rerun recording of a run: live to the web viewer and to ``run.rrd`` (docs/recording.md's contract).

One observer, :class:`RerunRecorder`, turns the trainer's records into rerun entities. It
runs behind a :class:`ppg_core.records.QueuedObserver`, batches snapshots and sends them as
columns (a few calls per batch instead of a few per scalar), and flushes the file every
epoch, so a run killed with SIGKILL leaves a file that replays up to its last epoch.

The file and the live view are two recording streams with the same recording id: the live
one (a gRPC stream to rerun's server) can break, and is then re-created (:mod:`ppg_viz.rerun.live`
says when and where) with the run's fixed parts sent again, while the file's stream never
depends on it.

The plane's fixed parts (axes, clip lines, shading) are drawn by :mod:`ppg_viz.rerun.plane`,
the layout by :mod:`ppg_viz.rerun.blueprint`; this module sends the data.
"""

from __future__ import annotations

import functools
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Concatenate, ParamSpec, Protocol

import numpy as np
import rerun as rr

from ppg_core.algorithms import PPG_CLIP, ClipRule, algorithm
from ppg_core.plane import classify_points, even_subsample
from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo, Settings
from ppg_core.settings import KeepSchedule

from ..palette import AXIS_LINE, CLIP_LINE, KL_COLOURS, OBJECTIVE_COLOURS
from ..plane_geometry import X_EXTENT, Y_EXTENT, PlaneLines
from .blueprint import blueprint
from .compact import CompactionError, compact_recording
from .live import (
    LIVE_HANG_SECS,
    HeldStream,
    Recovers,
    StreamBehind,
    drop_live_stream,
    flush_live_stream,
)
from .plane import log_clip, log_plane_frame

P = ParamSpec("P")
Stream = rr.RecordingStream | HeldStream
"""The file's stream, or the live view's (held)."""
SCHEMA_VERSION = 4
APPLICATION_ID = "ppg_viz"

def snapshot_scalars(record: IterationRecord, rule: ClipRule) -> dict[str, float]:
    """Every scalar entity of one snapshot, each path written beside the value it holds.

    docs/recording.md names these paths; ``rule`` is the run's own clip rule, whose clipped
    counts are ``counts/clip_*``. The early-stop target is drawn beside the KL estimators
    (NaN: no early stop).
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
    }


LABEL_AT = np.array([[-0.45 * X_EXTENT, Y_EXTENT + 0.03]], np.float32)
"""Where the plane's snapshot label is drawn: top left, above the axes' end."""

LIVE_POINTS = 1000
"""The live view's cloud of a snapshot whose epoch run.rrd keeps no cloud of: an even
subsample of this many points, so that the live plane always shows the epoch being trained
(every snapshot, at 1/4 of a 4000-sample epoch's points) and the rerun server's memory
stays small."""


def snapshot_label(record: IterationRecord, *, shown: int, points: str | None = None) -> str:
    """What the plane says of the cloud it draws: which snapshot, and how much of it."""
    total = int(record.log_ratio.shape[0])
    if record.pass_index is None:
        text = f"epoch {record.epoch}, iteration {record.iteration}"
    elif points == "loss":  # a library's minibatch loop (ppg_viz.api)
        text = f"roll-out {record.epoch}, pass {record.pass_index + 1}: as the loss saw them"
    else:
        text = f"roll-out {record.epoch}, after {record.minibatch} steps: the whole roll-out re-evaluated"
    if shown < total:
        text += f" ({shown} of {total} points)"
    return text


class LiveLink(Recovers, Protocol):
    """Where the live stream goes, and what to do when it breaks (:class:`ppg_viz.rerun.live.LiveView`)."""

    @property
    def grpc_url(self) -> str: ...
    def confirm(self) -> None: ...
    def unblock(self) -> None: ...


def watched(method: Callable[Concatenate[RerunRecorder, P], None]) -> Callable[Concatenate[RerunRecorder, P], None]:
    """Mark the recorder busy while ``method`` runs, for the live stream's watchdog."""

    @functools.wraps(method)
    def run(self: RerunRecorder, *args: P.args, **kwargs: P.kwargs) -> None:
        self._busy_since = time.monotonic()
        try:
            method(self, *args, **kwargs)
        finally:
            self._busy_since = None

    return run


DEFAULT_PLANE_EPOCHS = KeepSchedule(first_epochs=3, every_epochs=50)
"""The epochs whose snapshots keep their points unless ``--plane-first-epochs`` / ``--plane-every`` say otherwise."""


@dataclass(frozen=True)
class PlaneBudget:
    """Which snapshots keep their full point cloud (every scalar is always kept)."""

    epochs: KeepSchedule = DEFAULT_PLANE_EPOCHS
    """Every snapshot of the epochs it keeps keeps its points (``--plane-first-epochs``, ``--plane-every``)."""
    max_points: int | None = None
    """Keep at most this many points per snapshot (an even subsample); None keeps all."""


def config_markdown(info: RunInfo) -> str:
    rows = "\n".join(f"| `{key}` | `{value}` |" for key, value in info.config.items())
    versions = "\n".join(f"| `{key}` | `{value}` |" for key, value in info.versions.items())
    return (
        f"# {info.algo} on {info.env_id}\n\n"
        f"schema version: **{SCHEMA_VERSION}**, obs dim {info.obs_dim}, act dim {info.act_dim}, "
        f"epochs {info.total_epochs}\n\n| hyperparameter | value |\n|---|---|\n{rows}\n\n"
        f"| package | version |\n|---|---|\n{versions}\n"
    )


def time_columns(records: list[IterationRecord]) -> list[rr.TimeColumn]:
    """The snapshot timelines of a batch of records, for ``send_columns``: the four of every
    run, and ``pass`` and ``minibatch`` for a library's minibatch loop (schema 3)."""
    columns = [
        rr.TimeColumn(name, sequence=[getattr(record, name) for record in records])
        for name in ("update", "epoch", "iteration", "env_steps")
    ]
    if records[0].pass_index is not None:
        columns.append(rr.TimeColumn("pass", sequence=[record.pass_index or 0 for record in records]))
        columns.append(rr.TimeColumn("minibatch", sequence=[record.minibatch or 0 for record in records]))
    return columns


class RerunRecorder(BaseObserver):
    """Writes the run to rerun sinks. Wrap it in a QueuedObserver: it does I/O."""

    def __init__(
        self,
        rrd_path: Path,
        *,
        grpc_url: str | None = None,
        live: LiveLink | None = None,
        budget: PlaneBudget | None = None,
        points_batch_secs: float = 0.5,
        scalars_batch_secs: float = 5.0,
        extra_scalars: Callable[[IterationRecord], dict[str, float]] | None = None,
        library_run: bool = False,
        live_sink: Callable[[], rr.FileSink | rr.GrpcSink] | None = None,
    ) -> None:
        self.rrd_path = rrd_path
        self.live = live
        """Asked where to stream when the live stream breaks; without it a break ends the live view."""
        self.grpc_url = grpc_url if grpc_url is not None or live is None else live.grpc_url
        self.live_lost = False
        self.budget = budget if budget is not None else PlaneBudget()
        # Each send is a chunk per entity with its own schema: batching the 17 scalar paths
        # per epoch (or every few seconds) rather than per 0.25 s keeps a 1M-step file small
        # (docs/benchmarks.md, "Recording size"). Points go out more often, for the live view.
        self.points_batch_secs = points_batch_secs
        self.scalars_batch_secs = scalars_batch_secs
        self.extra_scalars = extra_scalars
        self.library_run = library_run
        self.live_sink = live_sink
        """Where the live stream goes instead of ``grpc_url`` (a second file: what a live view was sent)."""
        """The run is a library's (SB3, CleanRL): its layout adds the health check."""
        """A library's run adds scalars to each snapshot (:mod:`ppg_viz.api`): ``record -> {path: value}``."""
        self.recording: rr.RecordingStream | None = None
        """The file's stream."""
        self.live_recording: HeldStream | None = None
        """The live view's stream, while there is one: held, sent at each epoch's end and when the run pauses."""
        self._info: RunInfo | None = None
        self.file_path = rrd_path
        """The file this run writes: ``rrd_path``, or ``run.partN.rrd`` when resuming."""
        self._pending: list[IterationRecord] = []
        self._pending_since = 0.0
        self._pending_points: list[IterationRecord] = []
        self._pending_points_since = 0.0
        self._pending_live_points: list[IterationRecord] = []
        """Snapshots of epochs the file keeps no cloud of: the live view gets them subsampled."""
        self._pending_live_points_since = 0.0
        self._epoch_first_update: dict[int, int] = {}
        self._points_meaning: str | None = None
        self._settings: Settings | None = None
        self._rule: ClipRule = PPG_CLIP
        self._last_update = 0
        self._last_env_steps = 0
        self._last_epoch = 0
        self._busy_since: float | None = None
        """When the observer call in progress began (None between calls)."""
        self._ended = threading.Event()
        self._episode_columns_epoch: dict[int, tuple[int, int]] = {}
        """The batch (epoch, id) whose per-point facts each stream (by id) was sent last."""

    # ---- set-up ----------------------------------------------------------------------------

    def on_run_start(self, info: RunInfo) -> None:
        self._rule = algorithm(info.algo).clip_rule
        self._info = info
        self._points_meaning = info.config.get("points")
        self._settings = info.settings
        self.file_path = self.rrd_path
        if info.start_epoch > 0 and self.rrd_path.exists():  # a resumed run continues in a file of its own
            part = 2
            while (candidate := self.rrd_path.with_name(f"{self.rrd_path.stem}.part{part}.rrd")).exists():
                part += 1
            self.file_path = candidate
        self.recording = self._open(rr.FileSink(str(self.file_path)))
        if self.live_sink is not None:
            self.live_recording = self._open_live(self.live_sink())
        elif self.grpc_url is not None:
            self.live_recording = self._open_live(rr.GrpcSink(self.grpc_url))
        if self.live is not None:
            threading.Thread(target=self._watch_live, name="live-stream-watchdog", daemon=True).start()

    def _watch_live(self) -> None:
        """Free a call held by the live stream (:data:`ppg_viz.rerun.live.LIVE_HANG_SECS`): asked again
        every LIVE_HANG_SECS the same call is held, since a server that a page catching up holds
        back is waited for (:meth:`ppg_viz.rerun.live.LiveView.held_back`). The seconds are this
        thread's own ticks, not the clock's: a trainer stopped for a while (SIGSTOP, a suspended
        laptop) counts none, and its call in progress is not stuck."""
        watched_call, ticks = None, 0
        while not self._ended.wait(1.0):
            since, live = self._busy_since, self.live
            if since is None or since != watched_call:
                watched_call, ticks = since, 0
                continue
            ticks += 1
            if ticks >= LIVE_HANG_SECS and live is not None and self.live_recording is not None:
                ticks = 0
                live.unblock()

    def _open(self, sink: rr.FileSink | rr.GrpcSink) -> rr.RecordingStream:
        """A stream of this run's recording to ``sink``, with the run's fixed parts sent."""
        recording = self._stream(sink)
        self._start(recording)
        return recording

    def _open_live(self, sink: rr.FileSink | rr.GrpcSink, *, fixed_parts: bool = True) -> HeldStream:
        """The live view's stream: held, so that an open page draws once an epoch (:class:`HeldStream`),
        its start sent at once; the fixed parts only where the server does not hold them already."""
        recording = HeldStream(self._stream(sink))
        self._start(recording, fixed_parts=fixed_parts)
        recording.release()
        return recording

    def _stream(self, sink: rr.FileSink | rr.GrpcSink) -> rr.RecordingStream:
        info = self._info
        assert info is not None
        recording = rr.RecordingStream(APPLICATION_ID, recording_id=Path(info.run_dir).name)
        recording.set_sinks(sink, default_blueprint=blueprint(library_run=self.library_run))
        recording.send_recording_name(f"{info.algo} {info.env_id} seed {info.config.get('seed')}")
        return recording

    def _start(self, recording: Stream, *, fixed_parts: bool = True) -> None:
        """The stream's time, and the run's fixed parts (the static annotation, axes, series
        styles and config) unless ``fixed_parts`` is False."""
        info = self._info
        assert info is not None
        # The stream's time first: the static parts below ignore it, the clip lines take it.
        epoch = max(info.start_epoch, self._last_epoch)
        self._set_time(recording, update=self._last_update, epoch=epoch, iteration=0, env_steps=self._last_env_steps)
        if not fixed_parts:
            return
        recording.log(
            "run/config", rr.TextDocument(config_markdown(info), media_type=rr.MediaType.MARKDOWN), static=True
        )
        log_plane_frame(recording)
        for name, colour in OBJECTIVE_COLOURS.items():
            recording.log(
                f"objective/{name}", rr.SeriesLines(colors=[colour], names=[f"L_{name}"], widths=[2.0]), static=True
            )
        for name, colour in KL_COLOURS.items():
            recording.log(f"kl/{name}", rr.SeriesLines(colors=[colour], names=[name], widths=[1.5]), static=True)
        recording.log("entropy", rr.SeriesLines(colors=[(120, 60, 160, 255)], names=["entropy"]), static=True)
        for name in ("mean", "min", "max"):
            recording.log(
                f"epoch/return/{name}",
                rr.SeriesLines(names=[f"return {name}"], widths=[2.0 if name == "mean" else 1.0]),
                static=True,
            )
        assert self._settings is not None
        log_clip(recording, PlaneLines.of_settings(self._rule, self._settings))

    def _streams(self) -> list[Stream]:
        return [stream for stream in (self.recording, self.live_recording) if stream is not None]

    @staticmethod
    def _set_time(recording: Stream, *, update: int, epoch: int, iteration: int, env_steps: int) -> None:
        recording.set_time("update", sequence=update)
        recording.set_time("epoch", sequence=epoch)
        recording.set_time("iteration", sequence=iteration)
        recording.set_time("env_steps", sequence=env_steps)

    # ---- per snapshot ----------------------------------------------------------------------

    @watched
    def on_iteration(self, record: IterationRecord) -> None:
        if self.recording is None:
            return
        if record.settings != self._settings:  # new bounds apply from an epoch's first snapshot
            self._settings = record.settings
            lines = PlaneLines.of_settings(self._rule, record.settings)
            for stream in self._streams():
                self._set_time(
                    stream,
                    update=record.update,
                    epoch=record.epoch,
                    iteration=record.iteration,
                    env_steps=record.env_steps,
                )
                log_clip(stream, lines)
        now = time.monotonic()
        self._epoch_first_update.setdefault(record.epoch, record.update)
        if not self._pending:
            self._pending_since = now
        self._pending.append(record)
        if self.budget.epochs.keeps(record.epoch):
            if not self._pending_points:
                self._pending_points_since = now
            self._pending_points.append(record)
            if record.final or now - self._pending_points_since >= self.points_batch_secs:
                self._flush_points()
        elif self.live_recording is not None:  # the live view shows the present, subsampled
            if not self._pending_live_points:
                self._pending_live_points_since = now
            self._pending_live_points.append(record)
            if record.final or now - self._pending_live_points_since >= self.points_batch_secs:
                self._flush_live_points()
        if record.final or now - self._pending_since >= self.scalars_batch_secs:
            self._flush_scalars()

    def _flush_snapshots(self) -> None:
        self._flush_points()
        self._flush_scalars()

    def _flush_points(self) -> None:
        records, self._pending_points = self._pending_points, []
        for stream in self._streams() if records else []:
            self._log_points(stream, records)
        self._flush_live_points()

    def _flush_live_points(self) -> None:
        records, self._pending_live_points = self._pending_live_points, []
        if records and self.live_recording is not None:
            self._log_points(self.live_recording, records, limit=LIVE_POINTS)

    def _flush_scalars(self) -> None:
        records, self._pending = self._pending, []
        if not records or self.recording is None:
            return
        last = records[-1]
        self._last_update, self._last_env_steps = last.update, last.env_steps
        times = time_columns(records)
        columns: dict[str, list[float]] = {}
        for record in records:
            values = snapshot_scalars(record, self._rule)
            if self.extra_scalars is not None:
                values |= self.extra_scalars(record)
            for path, value in values.items():
                columns.setdefault(path, []).append(float(value))
        for stream in self._streams():
            for path, column in columns.items():
                stream.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=column))

    def _subsample(self, count: int, limit: int | None = None) -> np.ndarray | None:
        limits = [value for value in (self.budget.max_points, limit) if value is not None]
        return even_subsample(count, min(limits)) if limits else None

    def _log_points(self, recording: Stream, records: list[IterationRecord], limit: int | None = None) -> None:
        # ppg-viz's own epochs share one batch; a library's minibatch loop has one per pass.
        first, start = records[0], 0
        for end in range(1, len(records) + 1):
            if end == len(records) or records[end].batch is not first.batch:
                self._log_points_of_batch(recording, records[start:end], limit)
                if end < len(records):
                    first, start = records[end], end

    def _log_points_of_batch(
        self, recording: Stream, records: list[IterationRecord], limit: int | None = None
    ) -> None:
        batch = records[0].batch
        chosen = self._subsample(batch.advantages.shape[0], limit)
        pick = (lambda array: array) if chosen is None else (lambda array: array[chosen])
        advantages = pick(batch.advantages)
        positions, class_ids, lengths = [], [], []
        for record in records:
            upper, lower = self._rule.thresholds(record.settings)
            d = pick(record.log_ratio)
            positions.append(np.stack([advantages, d], axis=1))
            class_ids.append(classify_points(advantages, d, upper_line=upper, lower_line=lower).astype(np.uint16))
            lengths.append(d.shape[0])
        times = time_columns(records)
        points = rr.Points2D.columns(
            positions=np.concatenate(positions), class_ids=np.concatenate(class_ids)
        ).partition(lengths)
        # One radius per snapshot: rerun repeats the last radius over all the points.
        radii = rr.Points2D.columns(radii=np.full(len(lengths), -1.6, np.float32))
        # Nothing else per point and snapshot: d is the position's y and r = exp(d) (schema 4 dropped
        # the two named copies, 8 of a point's 18 bytes; read_run gives both).
        recording.send_columns("plane/points", indexes=times, columns=[*points, *radii])
        # The plane says which snapshot its cloud is, and how much of it is drawn.
        labels = [snapshot_label(record, shown=length, points=self._points_meaning) for record, length in zip(records, lengths, strict=True)]
        recording.send_columns(
            "plane/label",
            indexes=times,
            columns=rr.Points2D.columns(
                positions=np.tile(LABEL_AT, (len(labels), 1)),
                labels=labels,
                show_labels=[True] * len(labels),
                radii=np.full(len(labels), -0.1, np.float32),
                colors=np.tile(np.array(AXIS_LINE, np.uint8), (len(labels), 1)),
            ),
        )
        if self._episode_columns_epoch.get(id(recording)) != (batch.epoch, id(batch)):
            # Per-point facts of the roll-out, once per kept batch and stream (the same for all its snapshots).
            self._episode_columns_epoch[id(recording)] = (batch.epoch, id(batch))
            first = records[0]
            self._set_time(
                recording, update=first.update, epoch=first.epoch, iteration=first.iteration, env_steps=first.env_steps
            )
            recording.log(
                "plane/points",
                rr.AnyValues(
                    rollout_step=pick(batch.step_index),
                    env=pick(batch.env_index),
                    episode=pick(batch.episode_index),
                    advantage=advantages,
                ),
            )

    # ---- per epoch and events --------------------------------------------------------------

    @watched
    def on_epoch(self, record: EpochRecord) -> None:
        self._flush_snapshots()
        if self.recording is None:
            return
        self._last_epoch = record.epoch
        returns = record.episode_returns
        values = {
            "stop_iteration": record.stop_iteration,
            "value_loss": record.value_loss_after,
            "explained_variance": record.explained_variance,
            "policy_std": record.policy_std,
            "steps_per_second": record.steps_per_second,
        }
        if returns.size:
            values |= {"return/mean": returns.mean(), "return/min": returns.min(), "return/max": returns.max()}
            values["length"] = record.episode_lengths.mean()
        values = {name: value for name, value in values.items() if math.isfinite(value)}  # a library's run has no value fit
        if not self.budget.epochs.keeps(record.epoch):
            # Replay draws the last kept cloud at this epoch: the plane says so (the file only;
            # the live view got this epoch's own cloud, subsampled).
            kept = self.budget.epochs
            self._set_time(
                self.recording,
                update=self._epoch_first_update.get(record.epoch, self._last_update),
                epoch=record.epoch,
                iteration=0,
                env_steps=record.env_steps,
            )
            self.recording.log(
                "plane/label",
                rr.Points2D(
                    [LABEL_AT],
                    labels=[
                        f"epoch {record.epoch}: run.rrd keeps no cloud of it (it keeps the first {kept.first_epochs} "
                        f"epochs and every {kept.every_epochs}th): the points are an earlier epoch's"
                    ],
                    show_labels=True,
                    radii=[-0.1],
                    colors=[CLIP_LINE],
                ),
            )
        self._epoch_first_update.pop(record.epoch, None)
        for stream in self._streams():
            self._set_time(
                stream, update=self._last_update, epoch=record.epoch, iteration=0, env_steps=record.env_steps
            )
            for name, value in values.items():
                stream.log(f"epoch/{name}", rr.Scalars([float(value)]))
        self.recording.flush()  # the file holds every finished epoch, whatever happens next
        self._flush_live()

    def _flush_live(self) -> None:
        """Flush the live stream. One that broke (:func:`ppg_viz.rerun.live.flush_live_stream`:
        the rerun server died, or dropped the connection of a trainer that stalled) is replaced
        by a new stream to where the live link says, or live streaming stops (the file goes on).
        One whose server is held back by a viewer catching up stays, and is flushed again next time."""
        if self.live_recording is None:
            return
        broke = flush_live_stream(self.live_recording, self.live)
        if isinstance(broke, StreamBehind):
            return
        if broke is not None:
            self.live_recording = None
            if broke.url is None:
                self.live_lost = True
                return
            url = self.grpc_url = broke.url
            # The server holds the run's fixed parts: the one that dropped the stream from the
            # first stream, a restarted one from the run's files. Sent again, the plane's class
            # annotation is not found any more and the viewer draws rerun's default palette
            # (seen in Chromium after a 45 s stall, and on a page opened after it).
            self.live_recording = self._open_live(rr.GrpcSink(url), fixed_parts=False)
            self._episode_columns_epoch.pop(id(self.live_recording), None)
            return
        if self.live is not None:
            self.live.confirm()

    @watched
    def on_idle(self) -> None:
        """The run went quiet (paused, or stepped one snapshot, or between an epoch's end and the
        next roll-out's first snapshot): the snapshots still batched, and whatever the live
        stream holds (robot frames too), go out now, so that a paused live view shows where
        the run stands."""
        if self.recording is None:
            return
        self._flush_snapshots()
        if self.live_recording is not None and self.live_recording.holds:
            self._flush_live()

    @watched
    def on_event(self, record: EventRecord) -> None:
        if self.recording is None:
            return
        self._flush_snapshots()
        level = {
            "nan_guard": rr.TextLogLevel.ERROR,
            "dropped_frames": rr.TextLogLevel.WARN,
            "live_view_lost": rr.TextLogLevel.WARN,
            "live_view_back": rr.TextLogLevel.WARN,
            "robot_view_lost": rr.TextLogLevel.WARN,
            "health": rr.TextLogLevel.WARN,
            "control": rr.TextLogLevel.WARN,
        }.get(record.kind, rr.TextLogLevel.INFO)
        text = rr.TextLog(f"[{record.kind}] epoch {record.epoch}: {record.message}", level=level)
        for stream in self._streams():
            stream.set_time("update", sequence=record.update)
            stream.set_time("epoch", sequence=record.epoch)
            stream.set_time("iteration", sequence=record.iteration)
            stream.log("run/events", text)

    def log_frame(self, epoch: int, frame: int, png: bytes, update: int, env_steps: int) -> None:
        """One rendered robot frame (called from the robot renderer's thread)."""
        image = rr.EncodedImage(contents=png, media_type="image/png")
        for stream in self._streams():
            self._set_time(stream, update=update, epoch=epoch, iteration=0, env_steps=env_steps)
            stream.set_time("frame", sequence=frame)
            stream.log("robot/camera", image)

    @watched
    def on_run_end(self) -> None:
        self._flush_snapshots()
        if self.recording is not None:
            self._flush_live()
            if self.live_recording is not None:
                # Not waited for: a server held back by a page has taken the last epoch without
                # answering for it, and rerun's disconnect waits for that answer (seen: minutes).
                drop_live_stream(self.live_recording)
                self.live_recording = None
            self._ended.set()  # nothing live is sent from here on: the compaction may take long
            self.recording.flush()
            self.recording.disconnect()
            self.recording = None
            # Few, large chunks: the viewer's load time follows the chunk count (app/rerun/compact.py).
            try:
                compact_recording(self.file_path)
            except CompactionError as error:
                print(f"warning: {error}; {self.file_path} stays as written (whole, slower to replay)", file=sys.stderr)


__all__ = ["SCHEMA_VERSION", "LiveLink", "PlaneBudget", "RerunRecorder"]
