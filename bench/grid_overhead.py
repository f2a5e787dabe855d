"""The same short run alone and inside a one-run grid, side by side in one run of this script.

Alone: a headless run as ``ppg-viz train --no-viewer`` records it (the Trainer with run.rrd's
recorder, no plane file) in a fresh process, no Ray, with ``OMP_NUM_THREADS=1`` as Ray gives a
1-CPU task. In the grid: ``ppg-viz grid`` with that run only, one CPU per run (the same:
num_workers 1, torch_threads 1), its live view on (the task writes its plane file every epoch,
the driver tails the run folder into the rerun server and grid.rrd). Each pair runs back to
back, alternating order.
A third arm, the same grid with ``--no-viewer`` (no rerun server; the driver still writes grid.rrd),
says how much of it is the live view's server.
Printed per repeat: the run's training wall time (the last ``Time`` of its timing.csv) and the
process's end-to-end wall time (Ray's start-up included), and the ratios to the lone run.
Target: the run's wall time inside the grid at most 5% above the lone run's.

    .venv/bin/python bench/grid_overhead.py --env HopperBulletEnv-v0 --epochs 5 --repeats 2
"""

from __future__ import annotations

import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

PPG_VIZ = str(Path(sys.executable).parent / "ppg-viz")
ALONE = """
import json, sys
from ppg_core.config import TrainConfig
from ppg_core.records import QueuedObserver
from ppg_core.trainer import Trainer
from ppg_viz.rerun.recorder import RerunRecorder
config = TrainConfig.from_dict(json.loads(sys.argv[1]))
Trainer(config, run_dir=config.out, observers=[QueuedObserver(RerunRecorder(config.out / "run.rrd"))]).run()
"""
"""The grid task's run less what the grid adds to it (its plane file for the live view)."""


def run_wall_secs(run_dir: Path) -> float:
    with open(run_dir / "timing.csv", newline="") as handle:
        return float(list(csv.DictReader(handle))[-1]["Time"])


def alone(root: Path, env: str, epochs: int, steps: int) -> tuple[float, float]:
    import json

    from ppg_core.config import TrainConfig

    run_dir = root / "alone"
    config = TrainConfig(env=env, seed=1, epochs=epochs, steps_per_epoch=steps, num_envs=1, num_workers=1,
                         torch_threads=1, out=run_dir)  # fmt: skip
    # Ray sets OMP_NUM_THREADS to a task's CPUs in its worker; the lone run gets the same one thread.
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", ALONE, json.dumps(config.to_dict())], check=True, env=environment)
    return run_wall_secs(run_dir), time.perf_counter() - started


def grid(root: Path, env: str, epochs: int, steps: int, *, viewer: bool) -> tuple[float, float]:
    out = root / ("grid" if viewer else "grid-no-viewer")
    view = ["--port", "29876", "--web-port", "29090"] if viewer else ["--no-viewer"]
    started = time.perf_counter()
    subprocess.run([PPG_VIZ, "grid", "--out", str(out), "--envs", env, "--algos", "ppg",
                    "--seeds", "1", "--epochs", str(epochs), "--steps-per-epoch", str(steps), "--num-envs", "1",
                    "--cpus-per-run", "1", "--no-open", *view],
                   check=True, capture_output=True)  # fmt: skip
    return run_wall_secs(out / "runs" / env / "ppg" / "s1"), time.perf_counter() - started


def in_grid(root: Path, env: str, epochs: int, steps: int) -> tuple[float, float]:
    """The grid with its live view: its rerun server and the driver feeding it share the cores."""
    return grid(root, env, epochs, steps, viewer=True)


def in_grid_no_viewer(root: Path, env: str, epochs: int, steps: int) -> tuple[float, float]:
    """The grid without its rerun server (the driver still writes grid.rrd): Ray's part, and the driver's."""
    return grid(root, env, epochs, steps, viewer=False)


@dataclass(frozen=True)
class Args:
    """The same short run alone and inside a one-run grid, side by side."""

    env: str = "HopperBulletEnv-v0"
    epochs: int = 5
    steps_per_epoch: int = 4000
    repeats: int = 2
    """Pairs of runs, alternating which goes first."""


def main() -> None:
    args = tyro.cli(Args)
    ratios = []
    print(f"{args.env}, {args.epochs} epochs of {args.steps_per_epoch} steps, 1 CPU per run, the grid's live view on")
    print("repeat  alone run s  grid run s  ratio  grid --no-viewer run s  ratio   alone process s  grid process s")
    bare_ratios = []
    arms = [alone, in_grid, in_grid_no_viewer]
    for repeat in range(args.repeats):
        with tempfile.TemporaryDirectory() as folder:
            root = Path(folder)
            order = arms[repeat % 3 :] + arms[: repeat % 3]  # each arm goes first in turn
            results = {
                function.__name__: function(root, args.env, args.epochs, args.steps_per_epoch) for function in order
            }
        (alone_run, alone_total), (grid_run, grid_total) = results["alone"], results["in_grid"]
        bare_run = results["in_grid_no_viewer"][0]
        ratios.append(grid_run / alone_run)
        bare_ratios.append(bare_run / alone_run)
        print(
            f"{repeat:6d}  {alone_run:11.2f}  {grid_run:10.2f}  {ratios[-1]:5.3f}  {bare_run:22.2f}  "
            f"{bare_ratios[-1]:5.3f}   {alone_total:15.2f}  {grid_total:14.2f}"
        )
    print(f"median ratio grid / alone (run wall time): {statistics.median(ratios):.3f} (target <= 1.05)")
    print(f"median ratio grid --no-viewer / alone: {statistics.median(bare_ratios):.3f} (without the view's server)")


if __name__ == "__main__":
    main()
