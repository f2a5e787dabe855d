"""Training with the live view and robot clips on, against --no-viewer, side by side in one run.

    python bench/viewer_overhead.py --env AntBulletEnv-v0 --epochs 6 --rounds 2

Alternates the two set-ups (rounds x [viewer on, viewer off]), each a fresh run of
``--epochs`` epochs; compares env steps per second over whole epochs, skipping each run's
first epoch (worker start-up). "On" streams to a real ``rerun --serve-web`` on loopback and
renders a robot clip every ``--robot-every`` epochs in the render process; "off" writes
run.rrd only, without clips. With ``--page``, a headless Chromium keeps the live view's page
open during each "on" run (the user's set-up); without it no browser is connected, which
measures ppg-viz's own cost: on a 2-core machine a software-rendered page takes a core of its
own, so with ``--page`` the ratio holds the browser's CPU as much as ours.
"""

from __future__ import annotations

import csv
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path

import tyro
from chromium import page_open

from ppg_core.config import TrainConfig
from ppg_core.records import QueuedObserver
from ppg_core.trainer import Trainer
from ppg_viz.rerun.recorder import RerunRecorder
from ppg_viz.rerun.viewer import RerunWebViewer
from ppg_viz.robot import RobotRenderer


def run(config: TrainConfig, *, live: bool, page: bool = False, skip_epochs: int = 1) -> float:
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
            with page_open(viewer.url if viewer is not None and page else None):
                Trainer(config, run_dir=run_dir, observers=observers).run()
        finally:
            if viewer:
                viewer.stop()
        with open(run_dir / "timing.csv") as handle:
            rows = list(csv.DictReader(handle))[skip_epochs:]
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
    page: bool = False
    """Keep the live view's page open in headless Chromium during the "on" runs."""
    skip_epochs: int = 1
    """Epochs not counted at each run's start: the env workers' start-up, and with ``--page`` the
    viewer's own (about 40 s here, drawing in software), which a long run pays once."""


def main() -> None:
    args = tyro.cli(Args)
    # Both runs record env 0's simulator states (the core does, whoever watches); only "on" renders them.
    config = TrainConfig(env=args.env, epochs=args.epochs, robot_every=args.robot_every, robot_frames=args.robot_frames)
    on, off = [], []
    for _ in range(args.rounds):
        on.append(run(config, live=True, page=args.page, skip_epochs=args.skip_epochs))
        off.append(run(config, live=False, skip_epochs=args.skip_epochs))
    print(
        f"env {args.env}, {args.epochs} epochs per run (the first {args.skip_epochs} not counted), {args.rounds} rounds, "
        f"robot clip every {args.robot_every} epochs"
    )
    on_name = "live view + robot + page" if args.page else "live view + robot"
    print(f"{on_name:<24}: {statistics.fmean(on):7.0f} steps/s  (runs: {', '.join(f'{v:.0f}' for v in on)})")
    print(f"{'--no-viewer':<24}: {statistics.fmean(off):7.0f} steps/s  (runs: {', '.join(f'{v:.0f}' for v in off)})")
    print(f"{'ratio':<24}: {statistics.fmean(on) / statistics.fmean(off):.3f}")


if __name__ == "__main__":
    main()
