"""The rerun recording of a run: live to the web viewer and to ``run.rrd`` (docs/recording.md's contract).

One observer, :class:`RerunRecorder`, turns a run's records into rerun entities, whoever
produced them (the trainer, or a library's loop through :mod:`ppg_viz.api`): what the run is,
its rule and what its snapshots mean, it reads from ``RunInfo.producer``. It runs behind a
:class:`ppg_core.records.QueuedObserver` for the trainer, batches snapshots and sends them
as columns (:mod:`ppg_viz.rerun.snapshots`), and flushes the file every epoch, so a run
killed with SIGKILL leaves a file that replays up to its last epoch.

The file and the live view are two streams of one recording (:mod:`ppg_viz.rerun.streams`):
the live one can break, and is then re-created with the run's fixed parts not sent again,
while the file's stream never depends on it. The plane's fixed parts are drawn by
:mod:`ppg_viz.rerun.plane`, the layout by :mod:`ppg_viz.rerun.blueprint`.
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
from typing import Concatenate, ParamSpec

import rerun as rr

from ppg_core.plane import CLIP_RULES, PPG_CLIP, ClipRule
from ppg_core.records import (
    BaseObserver,
    EventRecord,
    IterationRecord,
    RolloutRecord,
    RunInfo,
    Settings,
)
from ppg_core.run_files import RunFolderError
from ppg_core.settings import KeepSchedule

from ..plane_geometry import PlaneLines
from .blueprint import blueprint
from .compact import CompactionError, compact_recording
from .live import LIVE_HANG_SECS, HeldStream
from .plane import log_clip
from .run_parts import SCHEMA_VERSION, epoch_scalars, log_fixed_parts, log_kept_elsewhere, send_epoch_columns
from .snapshots import LIVE_POINTS, PointsSender, send_scalars, set_snapshot_time
from .streams import APPLICATION_ID, LiveLink, RecordingStreams, Sink, Stream

P = ParamSpec("P")


EVENT_LEVELS = {
    "nan_guard": rr.TextLogLevel.ERROR,
    "dropped_frames": rr.TextLogLevel.WARN,
    "live_view_lost": rr.TextLogLevel.WARN,
    "live_view_back": rr.TextLogLevel.WARN,
    "robot_view_lost": rr.TextLogLevel.WARN,
    "health": rr.TextLogLevel.WARN,
    "control": rr.TextLogLevel.WARN,
}
"""``run/events``' level of an event kind (INFO for the others)."""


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


class RerunRecorder(BaseObserver):
    """Writes the run to rerun sinks. Wrap it in a QueuedObserver for the trainer: it does I/O.

    Args:
        rrd_path: the file (a resumed run writes ``run.partN.rrd`` beside it).
        live: the live view's link (its server's address, and what to do when it breaks).
        budget: which snapshots keep their clouds in the file.
        live_sink: where the live stream goes instead of ``live``'s server (a second file: what
            a live view was sent).
        epoch_flush_secs: the least seconds between two epochs' flushes (the batched snapshots,
            the file, the live view); 0, the trainer's: every epoch, so that a SIGKILL keeps every
            finished epoch. An LLM trainer's generation batches end many times a second: flushed
            each time, the recording cost more than the step (bench/trl_overhead.py).
    """

    def __init__(
        self,
        rrd_path: Path,
        *,
        live: LiveLink | None = None,
        budget: PlaneBudget | None = None,
        points_batch_secs: float = 0.5,
        scalars_batch_secs: float = 5.0,
        live_sink: Callable[[], Sink] | None = None,
        epoch_flush_secs: float = 0.0,
    ) -> None:
        self.rrd_path = rrd_path
        self.live = live
        self.budget = budget if budget is not None else PlaneBudget()
        # Each send is a chunk per entity with its own schema: batching the 17 scalar paths
        # per epoch (or every few seconds) rather than per 0.25 s keeps a 1M-step file small
        # (docs/benchmarks.md, "Recording size"). Points go out more often, for the live view.
        self.live_sink = live_sink
        self.epoch_flush_secs = epoch_flush_secs
        self._flushed_at = -math.inf
        self._pending_epochs: list[tuple[RolloutRecord, int]] = []
        """Epochs (with their first snapshot's update) not sent yet: :attr:`epoch_flush_secs`."""
        self.streams: RecordingStreams | None = None
        self._info: RunInfo | None = None
        self._points: PointsSender | None = None
        self.file_path = rrd_path
        """The file this run writes: ``rrd_path``, or ``run.partN.rrd`` when resuming."""
        self._pending, self._pending_points = Batch(scalars_batch_secs), Batch(points_batch_secs)
        self._pending_live_points = Batch(points_batch_secs)
        """Snapshots of epochs the file keeps no cloud of: the live view gets them subsampled."""
        self._epoch_first_update: dict[int, int] = {}
        self._settings: Settings | None = None
        self._rule: ClipRule = PPG_CLIP
        self._last_update = 0
        self._last_env_steps = 0
        self._last_epoch = 0
        self._busy_since: float | None = None
        """When the observer call in progress began (None between calls)."""
        self._ended = threading.Event()

    @property
    def recording(self) -> rr.RecordingStream | None:
        """The file's stream (None before the run starts and once it ended)."""
        return self.streams.file if self.streams is not None else None

    @property
    def live_recording(self) -> HeldStream | None:
        """The live view's stream, while there is one: held, sent at each epoch's end and when the run pauses."""
        return self.streams.held if self.streams is not None else None

    @property
    def live_lost(self) -> bool:
        return self.streams is not None and self.streams.live_lost

    # ---- set-up ----------------------------------------------------------------------------

    def on_run_start(self, info: RunInfo) -> None:
        self._rule = CLIP_RULES[info.producer.clip_rule]
        self._info = info
        self._settings = info.settings
        self._points = PointsSender(info.producer, self._rule, self.budget.max_points)
        resumed = info.start_epoch > 0 and self.rrd_path.exists()
        self.file_path = next_part(self.rrd_path) if resumed else self.rrd_path
        self.streams = RecordingStreams(
            recording_id=Path(info.run_dir).name,
            name=f"{info.title} seed {info.config.get('seed')}",
            blueprint=blueprint(points=info.producer.points),
            start=self._start,
            live=self.live,
        )
        self.streams.open_file(self.file_path)
        if self.live_sink is not None:
            self.streams.open_live(self.live_sink())
        elif self.live is not None:
            self.streams.open_live(rr.GrpcSink(self.live.grpc_url))
        if self.live is not None:
            live = self.live
            threading.Thread(
                target=watch_for_held_calls,
                args=(lambda: self._busy_since, lambda: self.live_recording is not None, live, self._ended),
                name="live-stream-watchdog",
                daemon=True,
            ).start()

    def _start(self, recording: Stream, fixed_parts: bool) -> None:
        """A new stream's time, and the run's fixed parts unless ``fixed_parts`` is False."""
        info = self._info
        assert info is not None and self._settings is not None
        # The stream's time first: the static parts ignore it, the clip lines take it.
        epoch = max(info.start_epoch, self._last_epoch)
        set_snapshot_time(recording, update=self._last_update, epoch=epoch, iteration=0, env_steps=self._last_env_steps)
        if fixed_parts:
            log_fixed_parts(recording, info, PlaneLines.of_settings(self._rule, self._settings))

    def _streams(self) -> list[Stream]:
        return self.streams.all() if self.streams is not None else []

    # ---- per snapshot ----------------------------------------------------------------------

    @watched
    def on_iteration(self, record: IterationRecord) -> None:
        if self.recording is None:
            return
        if record.settings != self._settings:  # new bounds apply from an epoch's first snapshot
            self._settings = record.settings
            lines = PlaneLines.of_settings(self._rule, record.settings)
            for stream in self._streams():
                set_snapshot_time(
                    stream, update=record.update, epoch=record.epoch, iteration=record.iteration,
                    env_steps=record.env_steps,
                )  # fmt: skip
                log_clip(stream, lines)
        self._epoch_first_update.setdefault(record.epoch, record.update)
        self._pending.add(record)
        if self.budget.epochs.keeps(record.epoch):
            if self._pending_points.add(record):
                self._flush_points()
        elif self.live_recording is not None and self._pending_live_points.add(record):  # the present, subsampled
            self._flush_live_points()
        if self._pending.due(record):
            self._flush_scalars()

    def _flush_snapshots(self) -> None:
        self._flush_points()
        self._flush_scalars()
        self._send_pending_epochs()

    def _flush_points(self) -> None:
        records = self._pending_points.take()
        assert self._points is not None or not records
        for stream in self._streams() if records else []:
            self._points.send(stream, records)  # type: ignore[union-attr]
        self._flush_live_points()

    def _flush_live_points(self) -> None:
        records = self._pending_live_points.take()
        if records and self.live_recording is not None and self._points is not None:
            self._points.send(self.live_recording, records, limit=LIVE_POINTS)

    def _flush_scalars(self) -> None:
        records = self._pending.take()
        if not records or self._info is None or self.recording is None:
            return
        last = records[-1]
        self._last_update, self._last_env_steps = last.update, last.env_steps
        send_scalars(self._streams(), records, self._info.producer, self._rule)

    def flush(self) -> None:
        """Send every snapshot batched so far and flush the file (a loop of a library's calls it
        after each snapshot it must not lose, :mod:`ppg_viz.api`)."""
        self._flush_snapshots()
        if self.streams is not None:
            self.streams.flush_file()

    # ---- per epoch and events --------------------------------------------------------------

    @watched
    def on_epoch(self, record: RolloutRecord) -> None:
        due = time.monotonic() - self._flushed_at >= self.epoch_flush_secs
        if due:
            self._flush_snapshots()
        if self.recording is None:
            return
        self._last_epoch = record.epoch
        first_update = self._epoch_first_update.pop(record.epoch, self._last_update)
        if not due:  # sent with the next flush, as columns
            self._pending_epochs.append((record, first_update))
            return
        self._send_pending_epochs()
        values = epoch_scalars(record)
        if not self.budget.epochs.keeps(record.epoch):
            # Replay draws the last kept cloud at this epoch: the plane says so (the file only;
            # the live view got this epoch's own cloud, subsampled).
            log_kept_elsewhere(self.recording, record, first_update, self.budget.epochs)
        for stream in self._streams():
            set_snapshot_time(
                stream, update=self._last_update, epoch=record.epoch, iteration=0, env_steps=record.env_steps
            )
            for name, value in values.items():
                stream.log(f"epoch/{name}", rr.Scalars([float(value)]))
        assert self.streams is not None
        self.streams.flush_file()  # the file holds every finished epoch, whatever happens next
        self._flushed_at = time.monotonic()
        self._flush_live()

    def _send_pending_epochs(self) -> None:
        """The epochs held back since the last flush (:attr:`epoch_flush_secs`), as columns."""
        pending, self._pending_epochs = self._pending_epochs, []
        if pending and self.recording is not None:
            send_epoch_columns(self._streams(), self.recording, pending, self.budget.epochs)

    def _flush_live(self) -> None:
        """Flush the live stream. One that broke (:func:`ppg_viz.rerun.live.flush_live_stream`:
        the rerun server died, or dropped the connection of a trainer that stalled) is replaced
        by a new stream to where the live link says, or live streaming stops (the file goes on).
        One whose server is held back by a viewer catching up stays, and is flushed again next time."""
        if self.streams is not None and self.streams.flush_live() and self._points is not None:
            assert self.live_recording is not None
            self._points.forget(self.live_recording)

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
        level = EVENT_LEVELS.get(record.kind, rr.TextLogLevel.INFO)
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
            set_snapshot_time(stream, update=update, epoch=epoch, iteration=0, env_steps=env_steps)
            stream.set_time("frame", sequence=frame)
            stream.log("robot/camera", image)

    @watched
    def on_run_end(self) -> None:
        self._flush_snapshots()
        if self.streams is None or self.recording is None:
            return
        self._flush_live()
        # Not waited for: a server held back by a page has taken the last epoch without
        # answering for it, and rerun's disconnect waits for that answer.
        self.streams.drop_live(wait=False)
        self._ended.set()  # nothing live is sent from here on: the compaction may take long
        try:
            self.streams.close_file()
        except RunFolderError as error:  # the file could not be written: nothing to compact
            print(f"ppg-viz: {error}", file=sys.stderr, flush=True)
            return
        # Few, large chunks: the viewer's load time follows the chunk count (app/rerun/compact.py).
        try:
            compact_recording(self.file_path)
        except CompactionError as error:
            print(f"warning: {error}; {self.file_path} stays as written (whole, slower to replay)", file=sys.stderr)


class Batch:
    """Snapshots held back to go out together: due ``secs`` after the first, or at an epoch's last."""

    def __init__(self, secs: float) -> None:
        self.secs = secs
        self.records: list[IterationRecord] = []
        self.since = 0.0

    def add(self, record: IterationRecord) -> bool:
        """Hold ``record``; True when the batch is due."""
        if not self.records:
            self.since = time.monotonic()
        self.records.append(record)
        return self.due(record)

    def due(self, record: IterationRecord) -> bool:
        return record.final or time.monotonic() - self.since >= self.secs

    def take(self) -> list[IterationRecord]:
        records, self.records = self.records, []
        return records


def next_part(rrd_path: Path) -> Path:
    """``run.partN.rrd``, the first N from 2 not taken: a resumed run's file of its own beside ``run.rrd``."""
    part = 2
    while (candidate := rrd_path.with_name(f"{rrd_path.stem}.part{part}.rrd")).exists():
        part += 1
    return candidate


def watch_for_held_calls(
    busy_since: Callable[[], float | None], streaming: Callable[[], bool], live: LiveLink, ended: threading.Event
) -> None:
    """Free a recorder call held by the live stream (:data:`ppg_viz.rerun.live.LIVE_HANG_SECS`):
    asked again every LIVE_HANG_SECS the same call is held, since a server that a page catching
    up holds back is waited for (:meth:`ppg_viz.rerun.live.LiveView.held_back`). The seconds are
    this thread's own ticks, not the clock's: a trainer stopped for a while (SIGSTOP, a suspended
    laptop) counts none, and its call in progress is not stuck."""
    watched_call, ticks = None, 0
    while not ended.wait(1.0):
        since = busy_since()
        if since is None or since != watched_call:
            watched_call, ticks = since, 0
            continue
        ticks += 1
        if ticks >= LIVE_HANG_SECS and streaming():
            ticks = 0
            live.unblock()


__all__ = ["APPLICATION_ID", "SCHEMA_VERSION", "LiveLink", "PlaneBudget", "RerunRecorder"]
