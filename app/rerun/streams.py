"""A recording's two streams: the file's, and the live view's, held and recovered when it breaks.

A training run's recorder (:mod:`ppg_viz.rerun.recorder`) and a grid's view
(:mod:`ppg_viz.experiments.grid_live`) both write one recording twice, under one recording
id: to a file, which never depends on the live view, and to rerun's server, through a
:class:`~ppg_viz.rerun.live.HeldStream` so that an open page draws once a flush. When the
live stream breaks, :func:`~ppg_viz.rerun.live.flush_live_stream` asks the live link where
to stream now and :class:`RecordingStreams` opens the new stream without the fixed parts,
which the server holds already (sent again, the viewer loses the plane's class annotation
and draws rerun's default palette: tests/test_faults.py's recoveries check the colours).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import rerun as rr
import rerun.blueprint as rrb

from ppg_core.run_files import RunFolderError

from .live import LIVE_FLUSH_SECS, HeldStream, Recovers, StreamBehind, drop_live_stream, flush_live_stream

APPLICATION_ID = "ppg_viz"
"""rerun's application id of every ppg-viz recording (a run's, a grid's, eval's)."""

Stream = rr.RecordingStream | HeldStream
"""The file's stream, or the live view's (held)."""

Sink = rr.FileSink | rr.GrpcSink

FILE_FLUSH_SECS = 10.0
"""How long a flush of the file's stream may take: a healthy disk takes milliseconds. rerun's
flush of a file sink that failed (a full disk) never returns, so without a bound a full disk
would hold the run, or a library's training loop, for good (tests/test_disk.py)."""

StartStream = Callable[[Stream, bool], None]
"""``(stream, fixed_parts)``: what a new stream is sent first; the fixed parts (static
annotation, axes, styles) only where ``fixed_parts`` is True."""


def park_failed(stream: rr.RecordingStream) -> None:
    """Hold a stream whose file sink failed where nothing waits on it, ever. rerun waits forever
    for a failed file sink in its flush, its disconnect and the stream's finalizer, so the stream
    is held by a daemon thread (whose references outlive the interpreter's exit) and rerun's own
    exit handler, which flushes every stream, is dropped: ppg-viz ends its streams itself, its
    loggers before rerun's handler would run (tests/test_disk.py's full disk exits at once)."""
    threading.Thread(target=lambda held=stream: threading.Event().wait(), name="failed-rrd-stream", daemon=True).start()
    rr.unregister_shutdown()


class LiveLink(Recovers, Protocol):
    """Where the live stream goes, and what to do when it breaks (:class:`ppg_viz.rerun.live.LiveView`)."""

    @property
    def grpc_url(self) -> str: ...
    def confirm(self) -> None: ...
    def unblock(self) -> None: ...


class RecordingStreams:
    """The file's stream and, while there is one, the live view's.

    Args:
        recording_id: shared by both streams (a page and the file show one recording).
        name: the recording's name in the viewer.
        blueprint: the layout sent with each stream.
        start: what each new stream is sent first (:data:`StartStream`).
        live: the live link, asked where to go when the live stream breaks; None: a break ends
            the live view (the file goes on).
    """

    def __init__(
        self,
        *,
        recording_id: str,
        name: str,
        blueprint: rrb.Blueprint,
        start: StartStream,
        live: LiveLink | None = None,
    ) -> None:
        self.recording_id, self.name, self.blueprint = recording_id, name, blueprint
        self.start = start
        self.live = live
        self.file: rr.RecordingStream | None = None
        self.file_path: Path | None = None
        self.held: HeldStream | None = None
        """The live view's stream, while there is one."""
        self.live_lost = False
        """The live stream broke and no server could be had again: the file goes on alone."""
        self.behind = False
        """The live stream's last flush timed out with its server held back (:class:`StreamBehind`)."""

    def open_file(self, path: Path) -> rr.RecordingStream:
        self.file_path = path
        self.file = self._new(rr.FileSink(str(path)))
        self.start(self.file, True)
        return self.file

    def open_live(self, sink: Sink, *, fixed_parts: bool = True, send_start: bool = True) -> HeldStream:
        """The live view's stream: held until each :meth:`flush`; its start sent at once (``send_start``)."""
        self.held = HeldStream(self._new(sink))
        self.start(self.held, fixed_parts)
        if send_start:
            self.held.release()
        return self.held

    def _new(self, sink: Sink) -> rr.RecordingStream:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        stream.set_sinks(sink, default_blueprint=self.blueprint)
        stream.send_recording_name(self.name)
        return stream

    def all(self) -> list[Stream]:
        return [stream for stream in (self.file, self.held) if stream is not None]

    def flush_file(self) -> None:
        """Everything sent so far into the file. One that cannot be written within
        :data:`FILE_FLUSH_SECS` is given up, the live view with it (nothing more is sent), with a
        :class:`~ppg_core.run_files.RunFolderError` saying so in one line."""
        if self.file is None:
            return
        try:
            self.file.flush(timeout_sec=FILE_FLUSH_SECS)
        except RuntimeError as error:  # rerun's flush raises RuntimeError for a sink's failure or a timeout
            file, self.file = self.file, None
            self.drop_live(wait=False)
            park_failed(file)
            path = self.file_path
            folder, name = (path.parent, path.name) if path is not None else ("?", "the recording")
            reason = str(error).splitlines()[0] if str(error) else f"no flush within {FILE_FLUSH_SECS:.0f} s"
            raise RunFolderError(
                f"run folder {folder}: {name} could not be written (rerun: {reason}; is the disk full?); "
                "it keeps what was flushed before, the run's other files go on",
                errno_code=None,
            ) from error

    def flush_live(self) -> bool:
        """Release and flush the live stream; True when it was replaced by a new one (which holds
        nothing of what the old one was sent). One that broke is replaced by a stream to where the
        live link says, or live streaming stops; one whose server a viewer catching up holds back
        stays, and is flushed again next time."""
        if self.held is None:
            return False
        broke = flush_live_stream(self.held, self.live)
        self.behind = isinstance(broke, StreamBehind)
        if broke is None:
            if self.live is not None:
                self.live.confirm()
            return False
        if isinstance(broke, StreamBehind):
            return False
        self.held = None
        if broke.url is None:
            self.live_lost = True
            return False
        self.open_live(rr.GrpcSink(broke.url), fixed_parts=False)
        return True

    def close_file(self) -> None:
        self.flush_file()
        if self.file is not None:
            self.file.disconnect()
            self.file = None

    def drop_live(self, *, wait: bool) -> bool:
        """End the live stream; with ``wait``, up to a flush's time unless its server is held back.
        True when it ended in that time. rerun's disconnect waits for the server to take what was
        sent, for as long as it takes none: never waited for longer."""
        held, self.held = self.held, None
        if held is None:
            return True
        return drop_live_stream(held, wait_secs=LIVE_FLUSH_SECS if wait and not self.behind else 0.0)


__all__ = ["APPLICATION_ID", "LiveLink", "RecordingStreams", "StartStream", "Stream"]
