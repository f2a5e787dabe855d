"""Training with the live view and robot clips on, against --no-viewer, side by side in one run.

    python bench/viewer_overhead.py --env AntBulletEnv-v0 --epochs 6 --rounds 2

Alternates the two set-ups (rounds x [viewer on, viewer off]), each a fresh run of
``--epochs`` epochs; compares env steps per second over whole epochs, skipping each run's
first epoch (worker start-up). "On" streams to a real ``rerun --serve-web`` on loopback and
renders a robot clip every ``--robot-every`` epochs in the render process; "off" writes
run.rrd only, without clips. No browser is connected (a browser's own CPU use is the
user's machine's business, and on these 2 cores it would measure Chromium, not us).
"""

from __future__ import annotations

import csv
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path

import tyro

from ppg_core.config import TrainConfig
from ppg_core.records import QueuedObserver
from ppg_core.trainer import Trainer
from ppg_viz.rerun.recorder import RerunRecorder
from ppg_viz.rerun.viewer import RerunWebViewer
from ppg_viz.robot import RobotRenderer


def run(config: TrainConfig, *, live: bool) -> float:
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        viewer = RerunWebViewer.start(grpc_port=19876, web_port=19090) if live else None
        try:
            recorder = RerunRecorder(run_dir / "run.rrd", grpc_url=viewer.grpc_url if viewer else None)
            observers = []
            if live:
                observers.append(
                    RobotRenderer(recorder.log_frame, every_epochs=config.robot_every, frames=config.robot_frames)
                )
            observers.append(QueuedObserver(recorder))
            Trainer(config, run_dir=run_dir, observers=observers).run()
        finally:
            if viewer:
                viewer.stop()
        with open(run_dir / "timing.csv") as handle:
            rows = list(csv.DictReader(handle))[1:]
    return len(rows) * config.steps_per_epoch / sum(float(row["EpochSecs"]) for row in rows)


@dataclass(frozen=True)
class Args:
    """Training with the live view and robot clips on, against --no-viewer, side by side in one run."""

    env: str = "AntBulletEnv-v0"
    epochs: int = 6
    rounds: int = 2
    robot_every: int = 10
    """The default of ppg-viz train."""
    robot_frames: int = 100


def main() -> None:
    args = tyro.cli(Args)
    # Both runs record env 0's simulator states (the core does, whoever watches); only "on" renders them.
    config = TrainConfig(env=args.env, epochs=args.epochs, robot_every=args.robot_every, robot_frames=args.robot_frames)
    on, off = [], []
    for _ in range(args.rounds):
        on.append(run(config, live=True))
        off.append(run(config, live=False))
    print(
        f"env {args.env}, {args.epochs} epochs per run, {args.rounds} rounds, robot clip every {args.robot_every} epochs"
    )
    print(f"live view + robot : {statistics.fmean(on):7.0f} steps/s  (runs: {', '.join(f'{v:.0f}' for v in on)})")
    print(f"--no-viewer       : {statistics.fmean(off):7.0f} steps/s  (runs: {', '.join(f'{v:.0f}' for v in off)})")
    print(f"ratio             : {statistics.fmean(on) / statistics.fmean(off):.3f}")


if __name__ == "__main__":
    main()
