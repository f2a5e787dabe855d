"""What an open live page costs per arrival of data: Chromium's CPU, nothing else running.

    python bench/page_arrivals.py --rrd RUN/run.rrd

Serves a real ``rerun --serve-web`` with ``RUN/run.rrd`` streamed in (the page's picture), opens
the page in headless Chromium (software WebGL, as on a machine without a GPU), waits for the
viewer to settle, then sends an epoch's worth of made-up data (80 snapshots of 1000 points and
12 scalar series, then the epoch's 4 scalars) every ``--epoch-secs`` in two ways, alternated:
all at once (what ``HeldStream`` sends), or in four pieces 0.5 s apart, then the epoch's end
(what the recorder sent before it: points twice a second). Prints the CPU of all Chromium
processes together, in % of one core, for each phase, and with nothing arriving.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import tyro
from chromium import page_open

from ppg_viz.rerun.blueprint import blueprint
from ppg_viz.rerun.viewer import RerunWebViewer

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
SERIES = [f"bench/series{index}" for index in range(12)]


def chromium_ticks() -> int:
    """User and system CPU ticks of every Chromium process on the machine."""
    total = 0
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if "chromium" not in Path(f"/proc/{pid}/cmdline").read_text():
                continue
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # a process that ended meanwhile
            continue
        total += int(fields[11]) + int(fields[12])
    return total


class Sender:
    """Made-up snapshots on the run's timelines, after the run's own last update."""

    def __init__(self, recording: rr.RecordingStream) -> None:
        self.recording = recording
        self.update = 10**6
        self.epoch = 10**4
        self.random = np.random.default_rng(0)

    def snapshots(self, count: int) -> None:
        updates = list(range(self.update, self.update + count))
        self.update += count
        times = [rr.TimeColumn("update", sequence=updates), rr.TimeColumn("epoch", sequence=[self.epoch] * count)]
        positions = self.random.normal(0.0, 0.1, (count * 1000, 2)).astype(np.float32)
        class_ids = self.random.integers(0, 4, count * 1000).astype(np.uint16)
        points = rr.Points2D.columns(positions=positions, class_ids=class_ids).partition([1000] * count)
        self.recording.send_columns("plane/points", indexes=times, columns=[*points])
        for path in SERIES:
            self.recording.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=self.random.random(count)))

    def epoch_end(self) -> None:
        self.recording.set_time("update", sequence=self.update)
        self.recording.set_time("epoch", sequence=self.epoch)
        for name in ("return/mean", "return/min", "return/max", "stop_iteration"):
            self.recording.log(f"epoch/{name}", rr.Scalars([float(self.random.random())]))
        self.epoch += 1
        self.recording.flush()


@dataclass(frozen=True)
class Args:
    """Chromium's CPU with an open live page, per way of sending an epoch."""

    rrd: Path
    """A run's run.rrd: what the page shows before the made-up epochs arrive."""
    epoch_secs: float = 3.5
    """Seconds from one epoch's data to the next (an AntBulletEnv-v0 epoch takes 4-7 s here)."""
    phase_secs: float = 28.0
    rounds: int = 2
    settle_secs: float = 45.0
    """Left to the viewer after the page opened (it starts and loads the file in software)."""


def main() -> None:
    args = tyro.cli(Args)
    if not args.rrd.is_file():
        print(f"bench: no file {args.rrd}; give a run's run.rrd with --rrd", file=sys.stderr)
        raise SystemExit(2)
    viewer = RerunWebViewer.start(grpc_port=19876, web_port=19090)
    recording = rr.RecordingStream("ppg_viz", recording_id="bench-page-arrivals")
    recording.set_sinks(rr.GrpcSink(viewer.grpc_url), default_blueprint=blueprint())
    recording.log_file_from_path(args.rrd)
    recording.flush()
    sender = Sender(recording)

    def at_once() -> None:
        sender.snapshots(80)
        sender.epoch_end()

    def in_pieces() -> None:
        for piece in range(4):
            sender.snapshots(20)
            recording.flush()
            if piece < 3:
                time.sleep(0.5)
        sender.epoch_end()

    phases = [("nothing arrives", None)]
    for _ in range(args.rounds):
        phases += [("an epoch at once", at_once), ("an epoch in 5 pieces", in_pieces)]
    results: dict[str, list[float]] = {}
    try:
        with page_open(viewer.url):
            time.sleep(args.settle_secs)
            for name, send in phases:
                ticks, started = chromium_ticks(), time.monotonic()
                while time.monotonic() - started < args.phase_secs:
                    epoch_started = time.monotonic()
                    if send is not None:
                        send()
                    time.sleep(max(0.0, args.epoch_secs - (time.monotonic() - epoch_started)))
                busy = (chromium_ticks() - ticks) / CLOCK_TICKS / (time.monotonic() - started)
                results.setdefault(name, []).append(100 * busy)
                print(f"{name:<22}: Chromium {100 * busy:4.0f}% of a core", flush=True)
    finally:
        recording.disconnect()
        viewer.stop()
    print(f"an epoch every {args.epoch_secs} s, {args.phase_secs} s a phase:")
    for name, values in results.items():
        print(f"{name:<22}: {', '.join(f'{value:.0f}' for value in values)}% of a core")


if __name__ == "__main__":
    main()
