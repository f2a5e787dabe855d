"""How long ``ppg-viz train --no-viewer`` takes before its first step and after its last epoch.

    python bench/startup.py --env AntBulletEnv-v0 --runs 3

Runs the command as a user types it (standard input not a terminal, so it exits when training
ends) and times, from the moment it is launched:

- start-up: until the first epoch begins: the line ``training ... on ...`` (printed just before
  the trainer starts) plus the trainer's own time to its first epoch's start, from timing.csv
  (``Time - EpochSecs`` of epoch 0: starting the env workers);
- the first epoch's end: when the first plane and epoch line are there to see (start-up plus
  the first epoch, which takes whatever start-up work overlaps it);
- shut-down: from the end of the last epoch (``Time`` of the last row) until the process has
  exited: saving, the robot clip in flight, stopping the servers, the interpreter's exit.

Extra arguments after ``--`` go to ``ppg-viz train`` (``-- --robot-every 0``).
"""

from __future__ import annotations

import csv
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro


@dataclass(frozen=True)
class Options:
    """Start-up and shut-down of a headless training run."""

    env: str = "AntBulletEnv-v0"
    epochs: int = 2
    steps_per_epoch: int = 2000
    runs: int = 3
    extra: tuple[str, ...] = field(default_factory=tuple)
    """More arguments for ``ppg-viz train``."""


@dataclass(frozen=True)
class Timing:
    startup_secs: float
    first_epoch_end_secs: float
    shutdown_secs: float
    total_secs: float


def time_one(options: Options, run_dir: Path) -> Timing:
    command = [
        str(Path(sys.executable).with_name("ppg-viz")), "train", "--env", options.env, "--epochs", str(options.epochs),
        "--steps-per-epoch", str(options.steps_per_epoch), "--no-viewer", "--out", str(run_dir), *options.extra,
    ]  # fmt: skip
    launched = time.perf_counter()
    process = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    assert process.stdout is not None
    training_line_at = None
    for line in process.stdout:
        if training_line_at is None and line.startswith("training "):
            training_line_at = time.perf_counter() - launched
    process.wait()
    exited_at = time.perf_counter() - launched
    if process.returncode != 0 or training_line_at is None:
        raise SystemExit(f"bench: {' '.join(command)} exited with code {process.returncode}")
    with open(run_dir / "timing.csv") as handle:
        rows = list(csv.DictReader(handle))
    first_epoch_start = training_line_at + float(rows[0]["Time"]) - float(rows[0]["EpochSecs"])
    first_epoch_end = training_line_at + float(rows[0]["Time"])
    last_epoch_end = training_line_at + float(rows[-1]["Time"])
    return Timing(first_epoch_start, first_epoch_end, exited_at - last_epoch_end, exited_at)


def main(options: Options) -> None:
    timings = []
    with tempfile.TemporaryDirectory() as folder:
        for index in range(options.runs):
            timing = time_one(options, Path(folder) / f"run{index}")
            timings.append(timing)
            print(
                f"run {index}: start-up {timing.startup_secs:5.2f} s, first epoch's end {timing.first_epoch_end_secs:5.2f} s, "
                f"shut-down {timing.shutdown_secs:5.2f} s, whole {timing.total_secs:5.1f} s",
                flush=True,
            )
    startup = statistics.median(timing.startup_secs for timing in timings)
    first_end = statistics.median(timing.first_epoch_end_secs for timing in timings)
    shutdown = statistics.median(timing.shutdown_secs for timing in timings)
    print(
        f"ppg-viz train --env {options.env} --no-viewer {' '.join(options.extra)}: median of {options.runs}: "
        f"start-up to the first epoch {startup:.2f} s, the first epoch's end {first_end:.2f} s, "
        f"shut-down after the last {shutdown:.2f} s"
    )


if __name__ == "__main__":
    main(tyro.cli(Options))
