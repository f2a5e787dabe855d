"""The live view's stream to rerun's server, and what ppg-viz does when that stream breaks.

``run.rrd`` is written by the trainer's own recording stream; the live view is a second
stream, to a ``rerun --serve-web`` child process (:mod:`app.rerun.viewer`). That stream
breaks when the server dies, and also when the trainer stalls for about 20 s or more (a
laptop suspended mid-run, a SIGSTOP): the server then drops the quiet connection, and
rerun's gRPC client, once severed, never re-connects by itself. So the recorder
(:mod:`app.rerun.recorder`) checks the stream at every epoch's flush and, when it broke, asks
:meth:`LiveView.recover` where to stream now: to the same server if it still runs, else to a
new one started on the same ports with the run's files so far, so the page shows the whole
run again. Each recovery prints one line and records one event; the file never depends on
any of it. docs/recording.md has the contract.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from app.rerun.viewer import RerunWebViewer
from app.serving import ServeError
from ppg_core.records import EventKind
from ppg_core.vector_env import exit_description

MAX_RECOVERIES_IN_A_ROW = 3
"""Recoveries with no successful send between them before the live view is given up (a
server that accepts connections but never takes data would otherwise cost a line an epoch)."""

Say = Callable[[EventKind, str], None]
"""Where a recovery is reported: the run's events (``Trainer.note``)."""


QUIET_RERUN_LOGS = "warn,re_grpc_client=off,re_sdk::recording_stream=off"
"""rerun's Rust log filter for a training run: rerun logs a broken live stream as ERROR lines on
stderr, when it breaks and again when the broken stream is dropped, and ppg-viz says it
once itself."""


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

    A :class:`app.serving.Server`: ``stop()`` stops whichever server runs now.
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
            if self._in_a_row > MAX_RECOVERIES_IN_A_ROW:
                self._give_up(
                    f"the stream to the rerun server broke {MAX_RECOVERIES_IN_A_ROW + 1} times in a row ({reason})"
                )
                return None
            if ended is None:  # the server runs: the trainer stalled, or the connection dropped
                self.recoveries += 1
                self._report(
                    "live_view_back",
                    f"live view re-connected: the stream to the rerun server (pid {self.viewer.process.pid}, still "
                    f"running) broke ({reason}); the view may miss the snapshots sent just before, "
                    f"{self.rrd_path.name} keeps them",
                )
                return self.viewer.grpc_url
            return self._restart(f"the rerun server (pid {self.viewer.process.pid}) {exit_description(ended)}")

    def confirm(self) -> None:
        """The live stream delivered an epoch: the next break starts a new count."""
        self._in_a_row = 0

    def _restart(self, why: str) -> str | None:
        old = self.viewer
        old.stop()  # reap it and free its ports (a console script may outlive the native server)
        try:
            new = RerunWebViewer.start(
                host=old.host, grpc_port=old.grpc_port, web_port=old.web_port, files=run_files(self.rrd_path)
            )
        except ServeError as error:
            self._give_up(f"{why}, and it could not be restarted ({error})")
            return None
        self.viewer = new
        self.recoveries += 1
        moved = "" if (new.grpc_port, new.web_port) == (old.grpc_port, old.web_port) else " (its ports were taken)"
        self._report(
            "live_view_lost",
            f"live view lost: {why}; restarted it with the run so far{moved}: reload {new.url}",
        )
        return new.grpc_url

    def _give_up(self, why: str) -> None:
        self.lost = True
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
