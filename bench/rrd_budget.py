"""How big a run's .rrd gets with the default budget, and what takes the space.

    python bench/rrd_budget.py --env HopperBulletEnv-v0 --total-steps 1000000   # trains, --no-viewer
    python bench/rrd_budget.py --run-dir runs/<run>                              # measures a finished run

Prints the file size against the 50 MB target for 1M steps, and the bytes of the point
clouds, the scalars and the robot frames side by side (from the chunks rerun's reader sees).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import tyro
from rerun.chunk import RrdReader

TARGET_MB_PER_MILLION_STEPS = 30.0
"""Issue 17: a 1M-step run's file at most 30 MB by default (the recording spec's budget is 50)."""


def measure(run_dir: Path) -> None:
    rrd = run_dir / "run.rrd"
    sizes: Counter[str] = Counter()
    snapshots_with_points = 0
    for chunk in RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        path = chunk.entity_path.lstrip("/")
        group = (
            "points"
            if path == "plane/points"
            else "robot frames"
            if path.startswith("robot")
            else "scalars and the rest"
        )
        sizes[group] += batch.nbytes
        if path == "plane/points" and "Points2D:positions" in batch.schema.names:
            snapshots_with_points += batch.num_rows
    import csv

    with open(run_dir / "progress.csv") as handle:
        rows = list(csv.DictReader(handle))
    steps = int(rows[-1]["TotalEnvInteracts"])
    megabytes = rrd.stat().st_size / 1e6
    per_million = megabytes / (steps / 1e6)
    print(f"run {run_dir.name}: {len(rows)} epochs, {steps:,} env steps, {snapshots_with_points} snapshots with points")
    print(
        f"run.rrd: {megabytes:.1f} MB on disk, {per_million:.1f} MB per 1M steps (target < {TARGET_MB_PER_MILLION_STEPS:.0f})"
    )
    total = sum(sizes.values())
    for group, size in sizes.most_common():
        print(f"  {group:<22} {size / 1e6:8.1f} MB in memory ({size / total:5.1%})")


@dataclass(frozen=True)
class Args:
    """How big a run's .rrd gets with the default budget; other flags go to ppg-viz train."""

    run_dir: Path | None = None
    """Measure this finished run instead of training one."""
    env: str = "HopperBulletEnv-v0"
    total_steps: int = 1_000_000


def main() -> None:
    args, extra = tyro.cli(Args, return_unknown_args=True)
    if args.run_dir is not None:
        measure(args.run_dir)
        return
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        command = [sys.executable, "-m", "ppg_viz.cli", "train", "--env", args.env, "--total-steps", str(args.total_steps),
                   "--no-viewer", "--out", str(run_dir), *extra]  # fmt: skip
        subprocess.run(command, check=True)
        measure(run_dir)


if __name__ == "__main__":
    main()
