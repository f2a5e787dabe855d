"""What an open page on ``ppg-viz grid``'s live view costs the grid's runs, by how often the view is updated.

    python bench/grid_page.py --env HopperBulletEnv-v0 --every-secs 2 10 30 --repeats 1

Runs the same small grid (``--algos ppg --seeds 1-2``, one CPU per run, one env each) with its
live view open in headless Chromium (software WebGL, as on a machine without a GPU), once per
``--live-every-secs`` value in ``--every-secs`` per repeat, the order rotating between repeats
(2 is the interval of the grid's looks at the run folders, so about what the default, 0,
every look, gives). Each
arrival makes the page redraw, for seconds of CPU in software. Printed per arm: the runs' mean
epoch time (epochs after the first ``--skip-epochs``, when the viewer's own start in software
is over), Chromium's CPU over the same stretch in % of one core, and each arm's epoch time
over the first arm's.
"""

from __future__ import annotations

import csv
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro
from chromium import page_open
from page_arrivals import CLOCK_TICKS, chromium_ticks

PPG_VIZ = str(Path(sys.executable).parent / "ppg-viz")
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?url=\S+)")


@dataclass(frozen=True)
class Args:
    """A small grid watched in Chromium, its live view updated at most every ``every_secs`` (one arm each)."""

    env: str = "HopperBulletEnv-v0"
    epochs: int = 80
    steps_per_epoch: int = 1000
    skip_epochs: int = 40
    """Each run's first epochs left out: the page's own start falls there (about 40 s in software on an idle
    machine, over a minute beside the grid's runs)."""
    every_secs: tuple[float, ...] = (2.0, 10.0)
    """The ``--live-every-secs`` of each arm; ratios are to the first."""
    repeats: int = 2


@dataclass(frozen=True)
class Arm:
    epoch_secs: float
    """The runs' mean epoch time, after the skipped epochs."""
    chromium_percent: float
    """Chromium's CPU from the first kept epoch's start to the grid's end, in % of one core."""


def epochs_of(run_dir: Path) -> list[tuple[float, float]]:
    """(end, length) of each epoch, in seconds since the run's start, from its timing.csv."""
    with open(run_dir / "timing.csv", newline="") as handle:
        return [(float(row["Time"]), float(row["EpochSecs"])) for row in csv.DictReader(handle)]


def grid_arm(root: Path, args: Args, every_secs: float) -> Arm:
    out = root / f"grid-{every_secs}"
    every = ["--live-every-secs", str(every_secs)]
    command = [PPG_VIZ, "grid", "--out", str(out), "--envs", args.env, "--algos", "ppg", "--seeds", "1-2",
               "--epochs", str(args.epochs), "--steps-per-epoch", str(args.steps_per_epoch), "--num-envs", "1",
               "--cpus-per-run", "1", "--no-open", "--serve-secs", "0", *every]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert process.stdout is not None
    printed = []
    for line in process.stdout:
        printed.append(line)
        if match := URL.search(line):
            break
    else:
        raise SystemExit("bench: the grid printed no live view address:\n" + "".join(printed))
    samples: list[tuple[float, int]] = []
    with page_open(match.group(1)):
        while process.poll() is None:
            samples.append((time.time(), chromium_ticks()))
            time.sleep(1.0)
    rest = process.stdout.read()
    if process.returncode != 0:
        raise SystemExit(f"bench: {' '.join(command)} exited with code {process.returncode}:\n{''.join(printed)}{rest}")
    runs = sorted((out / "runs" / args.env / "ppg").iterdir())
    lengths, kept_from = [], []
    for run_dir in runs:
        rows = epochs_of(run_dir)[args.skip_epochs :]
        if not rows:
            raise SystemExit(f"bench: {run_dir} has no epochs past --skip-epochs {args.skip_epochs}")
        lengths += [length for _, length in rows]
        started = (run_dir / "timing.csv").stat().st_mtime - epochs_of(run_dir)[-1][0]  # the run's start, wall clock
        kept_from.append(started + rows[0][0] - rows[0][1])
    kept = [(at, ticks) for at, ticks in samples if at >= min(kept_from)]
    if len(kept) < 2:
        raise SystemExit("bench: too few CPU samples after the skipped epochs: raise --epochs")
    percent = 100.0 * (kept[-1][1] - kept[0][1]) / CLOCK_TICKS / (kept[-1][0] - kept[0][0])
    return Arm(statistics.mean(lengths), percent)


def main() -> None:
    args = tyro.cli(Args)
    if not args.every_secs or min(args.every_secs) < 0:
        print("bench: --every-secs needs one or more values >= 0", file=sys.stderr)
        raise SystemExit(2)
    if args.skip_epochs >= args.epochs:
        print(f"bench: --skip-epochs {args.skip_epochs} leaves none of --epochs {args.epochs}", file=sys.stderr)
        raise SystemExit(2)
    print(f"{args.env}, 2 ppg runs of {args.epochs} epochs x {args.steps_per_epoch} steps, 1 CPU each, page open; "
          f"the first {args.skip_epochs} epochs of each run left out")  # fmt: skip
    print("repeat  --live-every-secs  epoch s  Chromium % of a core")
    ratios: dict[float, list[float]] = {every: [] for every in args.every_secs[1:]}
    for repeat in range(args.repeats):
        shift = repeat % len(args.every_secs)
        order = args.every_secs[shift:] + args.every_secs[:shift]  # each arm goes first in turn
        results = {}
        with tempfile.TemporaryDirectory() as folder:
            for every in order:
                results[every] = arm = grid_arm(Path(folder), args, every)
                print(f"{repeat:6d}  {every:17g}  {arm.epoch_secs:7.2f}  {arm.chromium_percent:8.0f}", flush=True)
        for every in ratios:
            ratios[every].append(results[every].epoch_secs / results[args.every_secs[0]].epoch_secs)
    for every, values in ratios.items():
        print(
            f"epoch time, every {every:g} s / every {args.every_secs[0]:g} s: " + ", ".join(f"{v:.3f}" for v in values)
        )


if __name__ == "__main__":
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    main()
