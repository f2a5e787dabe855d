"""The live view's stream to rerun's server, and what ppg-viz does when that stream breaks.

``run.rrd`` is written by the trainer's own recording stream; the live view is a second
stream, to a ``rerun --serve-web`` child process (:mod:`ppg_viz.rerun.viewer`). That stream
breaks when the server dies, and also when the trainer stalls for about 30 s (a laptop
suspended mid-run, a SIGSTOP): the server then drops the quiet connection, and
rerun's gRPC client, once severed, never re-connects by itself. So the recorder
(:mod:`ppg_viz.rerun.recorder`) checks the stream at every epoch's flush and, when it broke, asks
:meth:`LiveView.recover` where to stream now: to the same server if it still runs, else to a
new one started on the same ports with the run's files so far, so the page shows the whole
run again; a server that runs but takes no data is restarted the same way, unless it answers
(then a page loading the run so far holds it back, and it is given time). Each recovery
prints one line and records one event; the file never depends on any of it. This module
imports nothing of rerun's, so that :func:`quiet_rerun_logs` can run before rerun loads.
docs/recording.md has the contract.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from ppg_core.records import EventKind

from ..serving import ServeError
from .viewer import RerunWebViewer

LIVE_FLUSH_SECS = 10.0
"""How long an epoch's flush waits for the live stream: longer means the server took no data
(hung, or too slow to be live), and it is restarted (the file's flush always waits)."""

LIVE_HANG_SECS = 20.0
"""A recorder call this long is held by the live stream: rerun's send waits for room in a
queue that a hung server does not drain, and no timeout applies there. The server is then
stopped, which frees the call with an error, and restarted, unless it answers
(:meth:`LiveView.held_back`): then it is asked again every LIVE_HANG_SECS."""

LIVE_BEHIND_LIMIT_SECS = 120.0
"""How long a server that takes no data but answers is waited for before it is restarted.
rerun's server sends every new viewer the run so far, then what arrives, and takes no more
data while its slowest viewer is a full queue behind: a page opened late on a long run, drawn
in software, loads for tens of seconds. Restarted then, every open page would reload the
whole run and hold the new server back the same way, restart after restart
(tests/test_faults.py::test_a_rerun_server_held_back_by_a_viewer_is_waited_for_and_a_stopped_one_is_not)."""

MAX_RECOVERIES_IN_A_ROW = 3
"""Recoveries with no successful send between them before the live view is given up (a
server that accepts connections but never takes data would otherwise cost a line an epoch)."""

Say = Callable[[EventKind, str], None]
"""Where a recovery is reported: the run's events (``Trainer.note``)."""


QUIET_RERUN_LOGS = "warn,re_grpc_client=off,re_sdk::recording_stream=off,re_log_encoding=off,re_sdk::log_sink=error"
"""rerun's Rust log filter for a training run: rerun logs a broken live stream, and a file it
cannot write, as ERROR lines on stderr, when it breaks and again when the stream is dropped
(and, for a file it could not open, a WARN that it drops what it buffered for it), and ppg-viz
says each once itself (:mod:`ppg_viz.rerun.streams`)."""


def quiet_rerun_logs() -> None:
    """Use :data:`QUIET_RERUN_LOGS` unless the user set ``RUST_LOG``. rerun's bindings read it
    once, when they load: call this before anything imports rerun."""
    os.environ.setdefault("RUST_LOG", QUIET_RERUN_LOGS)


def run_files(rrd_path: Path) -> list[Path]:
    """``run.rrd`` and the files its resumed parts wrote (``run.part2.rrd`` ...), in order."""
    numbered = {path: path.stem.rsplit(".part", 1)[-1] for path in rrd_path.parent.glob(f"{rrd_path.stem}.part*.rrd")}
    parts = sorted(
        (path for path, number in numbered.items() if number.isdigit()), key=lambda path: int(numbered[path])
    )
    return [path for path in [rrd_path, *parts] if path.exists()]


class LiveView:
    """The running rerun server of a training run, and its recovery when the stream breaks.

    A :class:`ppg_viz.serving.Server`: ``stop()`` stops whichever server runs now.
    """

    def __init__(self, viewer: RerunWebViewer, rrd_path: Path, say: Say | None = None) -> None:
        self.viewer = viewer
        self.rrd_path = rrd_path
        self.say = say
        """Set once the trainer exists; until then recoveries print their line only."""
        self.lost = False
        """True once the live view is given up (the file goes on)."""
        self.recoveries = 0
        self._in_a_row = 0
        self._coming_back: str | None = None
        """The line to say once a stream re-opened to the same server delivers."""
        self._hung_pid: int | None = None
        """The server :meth:`unblock` stopped."""
        self._behind_since: float | None = None
        """When the server started to take no data while answering (:meth:`held_back`)."""
        self._lock = threading.Lock()

    @property
    def grpc_url(self) -> str:
        return self.viewer.grpc_url

    def recover(self, reason: str) -> str | None:
        """The live stream to :attr:`grpc_url` broke (rerun's ``reason``): where to stream now,
        or None to stream no more. Called from the recorder's thread."""
        with self._lock:
            if self.lost:
                return None
            self._in_a_row += 1
            ended = self.viewer.process.poll()
            pid = self.viewer.process.pid
            if self._in_a_row > MAX_RECOVERIES_IN_A_ROW:
                self._give_up(
                    f"the stream to the rerun server broke {MAX_RECOVERIES_IN_A_ROW + 1} times in a row ({reason})"
                )
                return None
            if ended is not None and pid == self._hung_pid:
                return self._restart(f"the rerun server (pid {pid}) took no data for {LIVE_HANG_SECS:.0f} s")
            if ended is not None:
                from ppg_core.vector_env import exit_description  # here: the vector env loads gymnasium

                return self._restart(f"the rerun server (pid {pid}) {exit_description(ended)}")
            if "timed out" in reason:  # it runs but took no data: hung, or held back too long
                taken = LIVE_FLUSH_SECS if self._behind_since is None else time.monotonic() - self._behind_since
                return self._restart(f"the rerun server (pid {pid}) took no data for {taken:.0f} s")
            # It runs and dropped the stream: the trainer stalled (the server drops a quiet
            # stream after about 30 s), or the connection broke. Said once the new stream
            # delivers (tests/test_faults.py::test_a_trainer_stalled_45_s_re_connects_its_live_stream_by_itself_and_says_so_once).
            self._coming_back = (
                f"live view re-connected: the stream to the rerun server (pid {pid}, still running) broke "
                f"({reason}); the view misses what was sent just before, {self.rrd_path.name} keeps it"
            )
            return self.viewer.grpc_url

    def held_back(self) -> bool:
        """The live stream took no data in time (a flush timed out, or a call was held by
        rerun's full send queue): whether to keep it and wait. True while the server answers
        (:meth:`RerunWebViewer.answers`: a viewer catching up holds it back, and what is queued
        goes once it has) for at most :data:`LIVE_BEHIND_LIMIT_SECS` in a row; False for a
        server that answers nothing (hung, stopped) or has been behind longer."""
        if not self.viewer.answers():
            return False
        now = time.monotonic()
        if self._behind_since is None:
            self._behind_since = now
        return now - self._behind_since < LIVE_BEHIND_LIMIT_SECS

    def server_ended(self) -> bool:
        """Whether the server's process has ended: its stream cannot hold, even where rerun's
        client has not noticed yet (a flush with nothing in flight returns quietly)."""
        return self.viewer.process.poll() is not None

    def serving(self) -> bool:
        """Whether the view is there, or coming back: a server that :meth:`unblock` stopped is
        restarted by the recorder, whose call it freed."""
        return not self.lost and (self.viewer.process.poll() is None or self.viewer.process.pid == self._hung_pid)

    def unblock(self) -> None:
        """The recorder has been held in the live stream for :data:`LIVE_HANG_SECS` (from its
        watchdog thread): stop the server, so that the stream fails and :meth:`recover` runs.
        Nothing to do while a recovery is under way (the recorder is in it, not stuck)."""
        if not self._lock.acquire(blocking=False):
            return
        try:
            if not self.lost and not self.held_back():
                self._hung_pid = self.viewer.process.pid
                self.viewer.stop()
        finally:
            self._lock.release()

    def confirm(self) -> None:
        """The live stream delivered an epoch: say a re-connection, and start a new count of breaks."""
        with self._lock:
            self._in_a_row = 0
            self._behind_since = None
            if self._coming_back is not None:
                self.recoveries += 1
                self._report("live_view_back", self._coming_back)
                self._coming_back = None

    def _restart(self, why: str) -> str | None:
        self._behind_since = None
        old = self.viewer
        old.stop()  # reap it and free its ports (a console script may outlive the native server)
        try:
            new = RerunWebViewer.start(
                host=old.host,
                grpc_port=old.grpc_port,
                web_port=old.web_port,
                files=run_files(self.rrd_path),
                memory_limit=old.memory_limit,
            )
        except ServeError as error:
            self._give_up(f"{why}, and it could not be restarted ({error})")
            return None
        self.viewer = new
        self.recoveries += 1
        if (new.grpc_port, new.web_port) == (old.grpc_port, old.web_port):
            # The page's own script sees the new server and reloads (app/rerun/page.py).
            where = f"an open page reloads by itself: {new.url}"
        else:
            where = f"its ports were taken, open {new.url}"
        self._report("live_view_lost", f"live view lost: {why}; restarted it with the run so far; {where}")
        return new.grpc_url

    def _give_up(self, why: str) -> None:
        self.lost = True
        self._coming_back = None
        self._report(
            "live_view_lost",
            f"live view lost: {why}; training goes on and {self.rrd_path.name} keeps everything: "
            f"watch it with ppg-viz replay {self.rrd_path}",
        )

    def _report(self, kind: EventKind, message: str) -> None:
        print(f"ppg-viz: {message}", file=sys.stderr, flush=True)
        if self.say is not None:
            self.say(kind, message)

    def stop(self) -> None:
        with self._lock:
            self.viewer.stop()


class LiveStream(Protocol):
    """What :func:`flush_live_stream` needs of a live ``rerun.RecordingStream``."""

    def flush(self, *, timeout_sec: float) -> None: ...

    def disconnect(self) -> None: ...


class SendsToRerun(LiveStream, Protocol):
    """What :class:`HeldStream` passes on to: a ``rerun.RecordingStream``."""

    def set_time(self, *args: Any, **kwargs: Any) -> None: ...
    def reset_time(self) -> None: ...
    def log(self, *args: Any, **kwargs: Any) -> None: ...
    def send_columns(self, *args: Any, **kwargs: Any) -> None: ...


class HeldStream:
    """A live stream that reaches the server in one burst per :meth:`release` instead of call by call.

    Why: every arrival makes an open page redraw for about a second, and a page drawn in
    software (a machine without a GPU) spends about 1.7 s of CPU on it, whatever arrived (one
    scalar or a cloud; docs/benchmarks.md, "Viewer overhead"). The recorder sends points twice a
    second during an update, scalars every 5 s and the robot a frame at a time, so the page drew
    all the time and took a core from training. Held, an epoch arrives once, at its end.

    What arrives, and in which order, is what was logged: each held ``log`` keeps the time its
    thread had set (rerun's time is per thread and stream), and is sent under it again;
    ``send_columns`` carries its own times. Thread-safe (the robot renderer logs from its own
    thread). :meth:`flush` releases, then flushes the stream below.
    """

    def __init__(self, stream: SendsToRerun) -> None:
        self.stream = stream
        self._held: list[tuple[str, tuple[Any, ...], dict[str, Any], dict[str, dict[str, Any]]]] = []
        self._holding = threading.Lock()
        self._releasing = threading.Lock()
        """One release at a time, so that two threads' releases cannot overtake each other."""
        self._times = threading.local()

    def _thread_times(self) -> dict[str, dict[str, Any]]:
        if not hasattr(self._times, "of"):
            self._times.of = {}
        times: dict[str, dict[str, Any]] = self._times.of
        return times

    def set_time(self, timeline: str, **time: Any) -> None:
        self._thread_times()[timeline] = time

    def reset_time(self) -> None:
        self._thread_times().clear()

    def log(self, *args: Any, **kwargs: Any) -> None:
        times = dict(self._thread_times())
        with self._holding:
            self._held.append(("log", args, kwargs, times))

    def send_columns(self, *args: Any, **kwargs: Any) -> None:
        with self._holding:
            self._held.append(("send_columns", args, kwargs, {}))

    @property
    def holds(self) -> int:
        """How many calls wait for the next release."""
        return len(self._held)

    def release(self) -> None:
        """Send everything held, in the order it was logged (rerun's SDK sends it on its own thread)."""
        with self._releasing:
            with self._holding:
                calls, self._held = self._held, []
            for method, args, kwargs, times in calls:
                if method == "log":
                    self.stream.reset_time()
                    for timeline, moment in times.items():
                        self.stream.set_time(timeline, **moment)
                    self.stream.log(*args, **kwargs)
                else:
                    self.stream.send_columns(*args, **kwargs)

    def flush(self, *, timeout_sec: float) -> None:
        self.release()
        self.stream.flush(timeout_sec=timeout_sec)

    def disconnect(self) -> None:
        with self._holding:
            self._held = []
        self.stream.disconnect()


class Recovers(Protocol):
    """What :func:`flush_live_stream` needs of the live link (:class:`LiveView`)."""

    def server_ended(self) -> bool: ...

    def held_back(self) -> bool: ...

    def recover(self, reason: str) -> str | None: ...


@dataclass(frozen=True)
class StreamBehind:
    """A live stream's flush timed out, and its server answers: a viewer catching up holds it
    back (:meth:`LiveView.held_back`). The stream stays; what it holds goes once the server takes it."""


@dataclass(frozen=True)
class StreamBroke:
    """A live stream's flush failed: ``url`` is where to stream now, or None to stop streaming live."""

    url: str | None


def flush_live_stream(stream: LiveStream, live: Recovers | None) -> StreamBroke | StreamBehind | None:
    """Flush ``stream`` for at most :data:`LIVE_FLUSH_SECS`; None when it held, :class:`StreamBehind`
    when it timed out but its server answers (kept, and flushed again at the next call).

    One that broke (the rerun server died, or dropped the connection of a process that stalled),
    or whose server's process has ended, is dropped and ``live`` is asked where to stream now (:meth:`LiveView.recover`). The training
    run's recorder and the grid's view both flush through here, so they recover alike."""
    try:
        stream.flush(timeout_sec=LIVE_FLUSH_SECS)
    except RuntimeError as error:  # rerun's flush raises RuntimeError for a sink's failure
        reason = str(error)
        if "timed out" in reason and live is not None and live.held_back():
            return StreamBehind()
    else:
        # rerun's client may not have noticed a dead server yet (a flush after a SIGKILL can
        # return quietly); the next epoch's data would go nowhere. Pinned by
        # tests/test_faults.py::test_a_killed_rerun_server_is_restarted_on_its_ports_with_the_whole_run_and_training_goes_on.
        if live is None or not live.server_ended():
            return None
        reason = "the server's process ended"
    drop_live_stream(stream)
    return StreamBroke(live.recover(reason) if live is not None else None)


def drop_live_stream(stream: LiveStream, *, wait_secs: float = 0.0) -> bool:
    """Drop a live stream on a thread of its own, waiting at most ``wait_secs`` for it; True
    when it ended within them. Why: rerun's ``disconnect`` sends what is queued and waits for
    the server to answer for it, for as long as the server takes no data (hung, or held back by
    a page catching up), even after a flush that went through
    (tests/test_faults.py::test_a_grid_whose_rerun_server_is_held_back_ends_within_a_flush_s_time)."""
    closing = threading.Thread(target=stream.disconnect, name="live-stream-close", daemon=True)
    closing.start()
    closing.join(wait_secs)
    return not closing.is_alive()
