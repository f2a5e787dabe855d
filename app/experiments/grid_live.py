"""The live view of a grid, and ``GRID_DIR/grid.rrd``: every run's curves and latest plane as it trains.

``ppg-viz grid`` serves one rerun web viewer (as ``train`` does, its address printed) and
writes the same log calls to ``GRID_DIR/grid.rrd``, so ``ppg-viz replay GRID_DIR/grid.rrd``
after the grid opens the same view. The grid's driver feeds both itself, with no network
from the runs: every run writes its run folder on storage the driver shares with every Ray
node (the grid checks that it does, :func:`ppg_viz.experiments.grid.check_shared_storage`), and
each time the driver reads the folders for its progress line (every
:data:`ppg_viz.experiments.grid.PROGRESS_SECS`) a :class:`GridView` reads what is new there: the
rows a run appended to its progress.csv since the last look (:class:`ProgressTail`) and its
``plane_latest.npz`` (:mod:`ppg_viz.experiments.grid_plane`) when that changed. So the view
works alike on a local Ray and across a cluster, and a run never waits on it: a task's only
extra work is the small plane file it writes once per epoch. grid.rrd gets every look at
once; the live stream gets every look too, or (``--live-every-secs``) holds them and sends
them together at most that often.

Entities (the layout of :mod:`ppg_viz.experiments.grid_recording`, shared with the report's
``report/grid.rrd``), on the timelines ``env_steps`` and ``epoch``:

====================================================  ======================  =============================================
``runs/<env>/<algo>/s<seed>/{return,entropy,kl}``     Scalars, per epoch      progress.csv's AverageEpRet, Entropy and KL;
                                                                              coloured by algo (SeriesLines, static)
``runs/<env>/<algo>/s<seed>/plane``                   AnnotationContext,      the single run's class names and colours,
                                                      Transform3D (static)    display transform and axes
``runs/<env>/<algo>/s<seed>/plane/points``            Points2D                the run's latest epoch's last snapshot (A-hat,
                                                                              d; at most 1000 points), one class id each
``runs/<env>/<algo>/s<seed>/plane/clip/*``            LineStrips2D            the run's clip lines
``runs/<env>/<algo>/s<seed>/plane/label``             Points2D (a label)      which epoch and iteration, and "retried" or
                                                                              "failed" when the run was
``grid/status``                                       TextDocument, static    every run's state: queued, running, retried,
                                                                              failed, done; epochs; the last error
``grid/events``                                       TextLog                 grid.log's lines (done, retry, failed) and the
                                                                              live view's own losses
====================================================  ======================  =============================================

A run's curve gets each epoch once, in order: a run that is retried resumes from its
checkpoint and cuts its progress.csv back to it (the file may shrink, or be replaced), and
the rows it then writes again for epochs already shown are skipped. A plane is logged at its
epoch's env steps, at most :data:`PLANES_PER_TICK` runs' per look (the ones shown longest ago
first) plus a run's last one when it ends, so that a long grid's file and the server's memory
grow by a few tens of MB an hour, not one cloud per epoch per run.

When the viewer dies or drops the stream the grid goes on: the stream is recovered as a
training run's is (:class:`ppg_viz.rerun.live.LiveView`: the same server, or a new one started
with ``grid.rrd`` so far), and given up after repeated breaks, each said in one line and in
``grid/events``; grid.rrd never depends on it.
"""

from __future__ import annotations

import csv
import functools
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Concatenate, ParamSpec

import numpy as np
import rerun as rr

from ppg_core.records import EventKind

from ..rerun.live import HeldStream, LiveView
from ..rerun.streams import RecordingStreams, Stream
from .grid_plane import PLANE_FILE, LatestPlane, read_plane_file
from .grid_recording import (
    EVENTS_PATH,
    METRICS,
    STATUS_PATH,
    grid_blueprint,
    log_plane_label,
    log_run_plane,
    log_run_styles,
    plane_label,
    send_run_rows,
    set_run_time,
)
from .manifest import Manifest, RunKey

GRID_RRD = "grid.rrd"
PLANES_PER_TICK = 2
"""Planes of running runs logged per look at the folders (every 2 s): at most about 10 KB a
second, 36 MB an hour, whatever the grid's size."""
LIVE_EVERY_SECS = 0.0
"""The least seconds between the live view's arrivals; 0: every look (grid.rrd gets every
look whatever this is, and a run's retry or failure goes at once). Each arrival makes an open
page redraw: drawn in software (a machine without a GPU), the grid's page spends about 5 s
at 1.7 cores on one, so a page fed at every look takes about a core; every 30 s, about half
of one (docs/benchmarks.md, "Grid page")."""
STATUS_EVERY_SECS = 30.0
"""How often ``grid/status`` is re-sent for its epoch counts alone (a state change re-sends it at once)."""


@dataclass(frozen=True)
class EpochRow:
    """One row of a run's progress.csv, as its curves need it."""

    epoch: int
    env_steps: int
    values: dict[str, float]
    """Metric of :data:`ppg_viz.experiments.grid_recording.METRICS` -> value (NaN when the epoch had no episode end)."""


class ProgressTail:
    """The rows a run's progress.csv gained since the last :meth:`new_rows`, each epoch once and in order.

    It reads from where it stopped, and only whole lines (a row being appended shows at the next
    look). A file that got shorter or was replaced (a resumed run cuts its rows back to its
    checkpoint, :meth:`ppg_core.run_files.RunFiles.truncate_to`) is read again from its start, and
    rows of epochs already given are skipped.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last_epoch = -1
        """The last epoch given (-1: none yet)."""
        self.last_env_steps = 0
        self._offset = 0
        self._identity: tuple[int, int] | None = None
        self._columns: list[str] | None = None

    def new_rows(self) -> list[EpochRow]:
        try:
            with open(self.path, "rb") as handle:
                status = os.fstat(handle.fileno())
                identity = (status.st_dev, status.st_ino)
                if identity != self._identity or status.st_size < self._offset:
                    self._identity, self._offset, self._columns = identity, 0, None
                handle.seek(self._offset)
                data = handle.read()
        except OSError:  # not written yet (a queued run), or going: the next look sees it
            return []
        whole = data[: data.rfind(b"\n") + 1]
        self._offset += len(whole)
        lines = whole.decode(errors="replace").splitlines()
        if self._columns is None and lines:
            self._columns, lines = next(csv.reader(lines[:1])), lines[1:]
        return [row for row in map(self._row, csv.reader(lines)) if row is not None]

    def _row(self, fields: list[str]) -> EpochRow | None:
        columns = self._columns or []
        if len(fields) != len(columns) or not fields[0].isdigit() or int(fields[0]) <= self.last_epoch:
            return None  # a cut line read after a file cut in place, or an epoch a resumed run redid
        named = dict(zip(columns, fields, strict=True))
        try:
            row = EpochRow(
                int(named["Epoch"]),
                int(named["TotalEnvInteracts"]),
                {metric: float(named[column]) for metric, column in METRICS.items()},
            )
        except (KeyError, ValueError):
            return None
        self.last_epoch, self.last_env_steps = row.epoch, row.env_steps
        return row


@dataclass
class RunView:
    """What the view shows of one run, and what it read of its folder."""

    key: RunKey
    run_dir: Path
    tail: ProgressTail
    state: str = "queued"
    attempt: int = 1
    note: str = ""
    """The run's last retry or failure line, for its status row and its plane's label."""
    plane_mtime_ns: int | None = None
    """The plane file's mtime when it was last logged."""
    plane_shown: LatestPlane | None = None
    plane_shown_at: float = -float("inf")
    settings_shown: object = None
    """The settings whose clip lines were logged last (they are logged again only when they change)."""

    @property
    def shown_state(self) -> str:
        """queued, running, retried (a second attempt, queued or running), failed or done."""
        return "retried" if self.attempt > 1 and self.state in ("queued", "running") else self.state

    def plane_note(self) -> str:
        return {"retried": f"retried (attempt {self.attempt})", "failed": "failed"}.get(self.shown_state, "")


P = ParamSpec("P")


def never_stops_the_grid(method: Callable[Concatenate[GridView, P], None]) -> Callable[Concatenate[GridView, P], None]:
    """The view is for watching: an error in it (a full disk under grid.rrd, a bug) is said once
    and the view stops, and the grid goes on."""

    @functools.wraps(method)
    def guarded(self: GridView, *args: P.args, **kwargs: P.kwargs) -> None:
        if self.failed:
            return
        try:
            method(self, *args, **kwargs)
        except Exception as error:
            self.failed = True
            print(
                f"ppg-viz: the grid's view stopped ({type(error).__name__}: {error}); the runs go on",
                file=sys.stderr,
                flush=True,
            )

    return guarded


@dataclass
class GridView:
    """The grid's recording, to ``GRID_DIR/grid.rrd`` and (with ``live``) to a rerun server.

    :meth:`update` after every look at the run folders, :meth:`event` for each line of grid.log,
    :meth:`close` at the end (whatever ends the grid).
    """

    grid_dir: Path
    keys: list[RunKey]
    live: LiveView | None = None
    live_every_secs: float = LIVE_EVERY_SECS
    """At most one arrival at the live view this often (:data:`LIVE_EVERY_SECS`; 0: every look)."""
    runs: dict[RunKey, RunView] = field(init=False)
    streams: RecordingStreams = field(init=False)
    """grid.rrd's stream and the live view's, held between releases (:mod:`ppg_viz.rerun.streams`)."""
    _live_sent_at: float = field(init=False, default=-float("inf"))
    _status_sent: str = field(init=False, default="")
    _status_states: tuple[str, ...] = field(init=False, default=())
    _status_sent_at: float = field(init=False, default=-float("inf"))
    failed: bool = field(init=False, default=False)
    """True once an error stopped the view (:func:`never_stops_the_grid`)."""
    _latest: tuple[int, int] = field(init=False, default=(0, 0))
    """(epoch, env steps): the furthest any run got, where the grid's own events are logged."""

    def __post_init__(self) -> None:
        self.runs = {
            key: RunView(key, key.run_dir(self.grid_dir), ProgressTail(key.run_dir(self.grid_dir) / "progress.csv"))
            for key in self.keys
        }
        self.streams = RecordingStreams(
            recording_id=f"grid-{self.grid_dir.resolve().name}-live",
            name=f"grid {self.grid_dir.resolve().name}",
            blueprint=grid_blueprint(self.keys),
            start=self._start,
            live=self.live,
        )
        self.streams.open_file(self.grid_dir / GRID_RRD)
        if self.live is not None:
            self.live.say = self._say_live
            self.streams.open_live(rr.GrpcSink(self.live.grpc_url), send_start=False)

    def _start(self, recording: Stream, fixed_parts: bool) -> None:
        """Every run's fixed parts, unless the server holds them already."""
        if fixed_parts:
            for key in self.keys:
                log_run_styles(recording, key)

    @property
    def file_recording(self) -> rr.RecordingStream | None:
        return self.streams.file

    @property
    def live_recording(self) -> HeldStream | None:
        """The live view's stream: held between releases (:class:`ppg_viz.rerun.live.HeldStream`)."""
        return self.streams.held

    def _streams(self) -> list[Stream]:
        return self.streams.all()

    # ---- what the driver tells ----------------------------------------------------------

    @never_stops_the_grid
    def update(self, manifest: Manifest, attempts: Mapping[str, int]) -> None:
        """Read what is new in every run folder and send it; then flush both streams."""
        for key, run in self.runs.items():
            entry = manifest.runs.get(key.name)
            if entry is not None:
                run.state, run.attempt = entry.state, attempts.get(key.name, run.attempt)
                if entry.state == "failed" and entry.error:
                    run.note = f"failed: {entry.error}"
            self._send_rows(run)
        # Planes: a run that ended always shows its last one; of the running ones, those shown longest ago first.
        changed = [run for run in self.runs.values() if self._plane_changed(run)]
        ended = [run for run in changed if run.state in ("done", "failed")]
        running = sorted((run for run in changed if run not in ended), key=lambda run: run.plane_shown_at)
        for run in ended + running[:PLANES_PER_TICK]:
            self._send_plane(run)
        self._send_status(manifest)
        self._flush(live=time.monotonic() - self._live_sent_at >= self.live_every_secs)

    @never_stops_the_grid
    def event(self, key: RunKey, kind: str, line: str, *, attempt: int) -> None:
        """A line of grid.log (``kind``: done, retry or failed), logged at the run's last epoch."""
        run = self.runs[key]
        self._send_rows(run)
        run.attempt = attempt
        if kind == "retry":
            run.note = line.split(" after: ", 1)[-1] if " after: " in line else line
            run.note = f"retried after: {run.note}"
        level = {"retry": rr.TextLogLevel.WARN, "failed": rr.TextLogLevel.ERROR}.get(kind, rr.TextLogLevel.INFO)
        for stream in self._streams():
            set_run_time(stream, epoch=max(run.tail.last_epoch, 0), env_steps=run.tail.last_env_steps)
            stream.log(EVENTS_PATH, rr.TextLog(line, level=level))
        if kind in ("retry", "failed") and run.plane_shown is not None:
            run.state = "queued" if kind == "retry" else "failed"
            self._send_label(run)
        if kind in ("retry", "failed"):
            self._flush()

    @never_stops_the_grid
    def close(self) -> None:
        """Send the last rows and planes, flush, and end both streams (the server is stopped by its owner)."""
        for run in self.runs.values():
            self._send_rows(run)
            if self._plane_changed(run):
                self._send_plane(run)
        self._flush()
        self.streams.close_file()
        # What the last flush sent is the server's; rerun's disconnect may still wait for it
        # to take it all, so the grid's end waits a flush's time at most (none when held back).
        if not self.streams.drop_live(wait=True):
            print(
                "ppg-viz: the live view's server was taking no data at the grid's end, so its page may "
                f"miss the last looks; {GRID_RRD} has them all",
                file=sys.stderr,
                flush=True,
            )

    # ---- sending ------------------------------------------------------------------------

    def _send_rows(self, run: RunView) -> None:
        rows = run.tail.new_rows()
        if not rows:
            return
        epochs = np.array([row.epoch for row in rows], np.int64)
        env_steps = np.array([row.env_steps for row in rows], np.int64)
        values = {metric: np.array([row.values[metric] for row in rows], np.float64) for metric in METRICS}
        for stream in self._streams():
            send_run_rows(stream, run.key, epochs=epochs, env_steps=env_steps, values=values)
        self._latest = max(self._latest, (rows[-1].epoch, rows[-1].env_steps))

    def _plane_changed(self, run: RunView) -> bool:
        try:
            mtime_ns = (run.run_dir / PLANE_FILE).stat().st_mtime_ns
        except OSError:
            return False
        return mtime_ns != run.plane_mtime_ns

    def _send_plane(self, run: RunView) -> None:
        path = run.run_dir / PLANE_FILE
        try:
            mtime_ns = path.stat().st_mtime_ns
        except OSError:
            return
        plane = read_plane_file(path)
        if plane is None:
            return
        run.plane_mtime_ns, run.plane_shown, run.plane_shown_at = mtime_ns, plane, time.monotonic()
        clip_lines = plane.settings != run.settings_shown
        run.settings_shown = plane.settings
        for stream in self._streams():
            log_run_plane(stream, run.key, plane, note=run.plane_note(), clip_lines=clip_lines)

    def _send_label(self, run: RunView) -> None:
        """Re-label the plane shown (its run was retried or failed since), at that plane's epoch."""
        plane = run.plane_shown
        assert plane is not None
        for stream in self._streams():
            set_run_time(stream, epoch=plane.epoch, env_steps=plane.env_steps)
            log_plane_label(stream, run.key, plane_label(run.key, plane, run.plane_note()))

    def _send_status(self, manifest: Manifest) -> None:
        states = tuple(f"{run.shown_state} {run.attempt} {run.note}" for run in self.runs.values())
        now = time.monotonic()
        if states == self._status_states and now - self._status_sent_at < STATUS_EVERY_SECS:
            return
        text = self.status_markdown(manifest)
        if text != self._status_sent:
            document = rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN)
            for stream in self._streams():
                stream.log(STATUS_PATH, document, static=True)
        self._status_sent, self._status_states, self._status_sent_at = text, states, now

    def status_markdown(self, manifest: Manifest) -> str:
        """``grid/status``: the grid's counts, then one row per run."""
        counts = manifest.counts()
        rows = "\n".join(
            f"| {run.key.name} | {run.shown_state} | {run.attempt} | {run.tail.last_epoch + 1} | {run.note.replace('|', '/')} |"
            for run in self.runs.values()
        )
        return (
            f"**grid {self.grid_dir.name}**: {counts['done']} done, {counts['running']} running, "
            f"{counts['failed']} failed, {counts['queued']} queued\n\n"
            f"| run | state | attempt | epochs | note |\n|---|---|---|---|---|\n{rows}\n"
        )

    # ---- the live stream ----------------------------------------------------------------

    def _flush(self, *, live: bool = True) -> None:
        """Flush the file, then (``live``) release and flush the live stream; a live stream that
        broke is recovered as a training run's is (:meth:`ppg_viz.rerun.live.LiveView.recover`),
        or given up."""
        self.streams.flush_file()
        if not live or self.streams.held is None or self.live is None:
            return
        self._live_sent_at = time.monotonic()
        self.streams.flush_live()

    def _say_live(self, kind: EventKind, message: str) -> None:
        """A loss or recovery of the live view (LiveView prints its line itself): into the grid's events."""
        epoch, env_steps = self._latest
        for stream in self._streams():
            set_run_time(stream, epoch=epoch, env_steps=env_steps)
            stream.log(EVENTS_PATH, rr.TextLog(f"[{kind}] {message}", level=rr.TextLogLevel.WARN))
