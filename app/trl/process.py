"""The default sink of :func:`~ppg_viz.trl.watch`: the run's recording in a process of its own.

Why a process: a tiny model's training step is a few milliseconds of Python, and the recording
(the rule on a micro-batch, the rows of progress.csv, rerun's arrays) is about a millisecond of
Python per snapshot. On a thread of the training process the two take turns on one interpreter
lock, and the training thread waits for the recording's turn; in a process of its own the
recording runs beside the training (bench/trl_overhead.py measures what is left).

The training side (:class:`RecordingProcess`) makes the run folder at ``watch()`` (a folder that
exists or cannot be written is one line there), starts ``python -m ppg_viz.trl.process`` in a
session of its own, and hands it each loss call pickled, over its stdin, from a feeder thread:
the training thread only pickles. The recording side (:func:`main`) finishes each call into a
snapshot (:func:`~.capture.finish`: the same function the hook would run, on the same values)
and records it (:class:`~.recording.TrlRecording`).

Nothing told is lost: the recording side ends when its stdin does, whether the script closed
the sink (training's end, or at interpreter exit), ended without a goodbye or was killed
(SIGKILL included): it records every call that reached it, then ends the last generation batch
and compacts run.rrd. Ctrl-C in the terminal does not reach it (its own session), so it never
stops half-way through a write. A recording that fails (a full disk) says so in one line and
training goes on.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Final

from ..plane_logger.at_exit import close_at_exit, closed
from .capture import LossCall, TokenTexts, finish
from .hook import say
from .snapshot import TokenSnapshot, TrlRunFacts

CLOSE_SECS: Final = 120.0
"""How long closing waits for the recording side to write its last records and compact run.rrd."""

_HEADER: Final = struct.Struct("<Q")
"""Each message on the pipe: its length (8 bytes, little-endian), then its pickle."""


def _pickled(item: Any) -> bytes:
    data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


def _read(stream: IO[bytes]) -> Any | None:
    """The next message, or None at the end of the stream (or a message cut short by a killed writer)."""
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    data = stream.read(size)
    return pickle.loads(data) if len(data) == size else None


class RecordingProcess:
    """The sink that records in its own process: ``take_call`` (and ``__call__`` for a finished
    snapshot) on the training thread, ``close`` at training's end or at interpreter exit."""

    def __init__(self, out: Path, facts: TrlRunFacts, tokenizer: Any) -> None:
        from .recording import create_run_folder  # no rerun here: the recording side loads it

        create_run_folder(out, facts)
        self.run_dir = out
        self._facts = facts
        self.closed = False
        try:
            tokenizer_bytes: bytes | None = pickle.dumps(tokenizer, protocol=pickle.HIGHEST_PROTOCOL)
            self._texts: TokenTexts | None = None
        except Exception:  # a processing class that does not pickle: calls are finished here instead
            tokenizer_bytes, self._texts = None, TokenTexts(tokenizer)
        self._process = subprocess.Popen(
            [sys.executable, "-m", "ppg_viz.trl.process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            start_new_session=True,  # the terminal's Ctrl-C is the script's, not the recording's
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._queue.put(_pickled((str(out), facts, tokenizer_bytes)))
        self._gone = False
        """The recording side stopped reading (it said why, or :meth:`close` will)."""
        self._feeder = threading.Thread(target=self._feed, name="trl-recording-feeder", daemon=True)
        self._feeder.start()
        close_at_exit(self)

    def take_call(self, call: LossCall) -> None:
        """One loss call, finished on the recording side (here when the tokenizer did not pickle)."""
        self._put(call if self._texts is None else finish(call, self._facts, self._texts))

    def __call__(self, snapshot: TokenSnapshot) -> None:
        """A finished snapshot (a sink's ordinary call)."""
        self._put(snapshot)

    def _put(self, item: LossCall | TokenSnapshot) -> None:
        if not self._gone and not self.closed:
            self._queue.put(_pickled(item))

    def _feed(self) -> None:
        """The feeder thread: each message into the pipe, in order; the pipe's writes wait without
        holding the interpreter lock. A recording side that is gone ends the feeding."""
        stdin = self._process.stdin
        assert stdin is not None
        while (data := self._queue.get()) is not None:
            if self._gone:
                continue
            try:
                stdin.write(data)
                stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                self._gone = True
        with contextlib.suppress(BrokenPipeError, OSError):
            stdin.close()  # the recording side's end of input: it finishes and compacts run.rrd

    def close(self) -> None:
        """Hand over what is queued, end the recording side's input and wait for it to finish
        (at most :data:`CLOSE_SECS`; past that it finishes on its own). Once."""
        if self.closed:
            return
        self.closed = True
        closed(self)
        self._queue.put(None)
        deadline = time.monotonic() + CLOSE_SECS
        self._feeder.join(timeout=CLOSE_SECS)  # a recording side that stopped reading must not hang the script
        try:
            if self._feeder.is_alive():
                raise subprocess.TimeoutExpired(self._process.args, CLOSE_SECS)
            code = self._process.wait(timeout=max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            say(
                f"the recording of {self.run_dir} is still writing after {CLOSE_SECS:.0f} s; "
                f"it finishes on its own (process {self._process.pid})"
            )
            return
        if code < 0:
            name = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else str(-code)
            say(f"the recording process of {self.run_dir} was ended by {name}; {self.run_dir} keeps what it wrote")


def main() -> None:
    """The recording side: read the run's facts, then loss calls and snapshots, until stdin ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)  # a few small reductions per call: never the training's cores
    stream = sys.stdin.buffer
    head = _read(stream)
    if head is None:
        return
    out, facts, tokenizer_bytes = head
    from ..rerun.live import quiet_rerun_logs

    quiet_rerun_logs()  # before rerun loads
    recording: Any = None
    try:
        from .recording import TrlRecording

        texts = TokenTexts(pickle.loads(tokenizer_bytes) if tokenizer_bytes is not None else None)
        recording = TrlRecording(Path(out), facts)
    except Exception as error:
        say(f"recording stopped: {error}; training goes on, {out} keeps what came before")
        recording = None
    while (item := _read(stream)) is not None:
        if recording is None:
            continue  # said already: read on, so that the training side's writes never block
        try:
            recording.take(item if isinstance(item, TokenSnapshot) else finish(item, facts, texts))
        except Exception as error:
            say(f"recording stopped: {error}; training goes on, {out} keeps what came before")
            with contextlib.suppress(Exception):
                recording.abandon()
            recording = None
    if recording is not None:
        try:
            recording.close()
        except Exception as error:
            say(f"recording stopped: {error}; {out} keeps what came before")


def recording_sink(out: Path, facts: TrlRunFacts, tokenizer: Any = None) -> RecordingProcess:
    """The sink :func:`ppg_viz.trl.watch` uses when given none: a run folder at ``out``, recorded
    in its own process; ``tokenizer`` gives the tokens their text."""
    return RecordingProcess(Path(out), facts, tokenizer)


if __name__ == "__main__":
    main()
