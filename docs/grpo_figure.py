"""The README's picture of a real TRL GRPOTrainer run in the plane (``assets/grpo_plane.png``).

Trains TRL's GRPOTrainer (its default loss, DAPO's, with ``epsilon_high=0.28``) on the toy task
of :mod:`ppg_viz.trl.toy` (a small Qwen2 from a config, the "count the a's" reward) with
``ppg_viz.trl.watch`` (unless the run folder holds a finished run already), then draws one late
snapshot: every completion token of one micro-batch at (A, d) exactly as ``_compute_loss``
computed them, coloured by TRL's own classes, the lines d = log(1 + epsilon_high) and
d = log(1 - epsilon) with their clip regions, and beside it the reward per generation batch.

    python docs/grpo_figure.py                     # trains (a few minutes on 2 cores), then the PNG
    python docs/grpo_figure.py --run runs/grpo-toy --out /tmp/grpo.png
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # a file, never a window

import matplotlib.pyplot as plt
import numpy as np
import tyro
from plane_figure import LABEL_BOX, colour

from ppg_core.plane import PointClass
from ppg_viz.palette import CLASS_COLOURS, CLIP_LINE, CLIP_REGION
from ppg_viz.rerun.rrd import read_run


@dataclass(frozen=True)
class Args:
    """Train GRPO on the toy task with the plane, and draw a late snapshot beside the reward."""

    run: Path = Path("runs/grpo-toy")
    steps: int = 80
    """Optimizer steps (each a micro-batch of 16 completions, 2 iterations per generation batch)."""
    out: Path = Path("assets/grpo_plane.png")
    dpi: int = 150


def train(args: Args) -> None:
    import torch

    from ppg_viz.trl import toy, watch

    torch.set_num_threads(1)
    trainer = toy.trainer(
        args.run / "trainer", num_iterations=2, max_steps=args.steps, per_device_train_batch_size=16,
        epsilon_high=0.28, learning_rate=1e-2, hidden_size=32, logging_steps=1000,
    )  # fmt: skip
    watch(trainer, args.run / "plane")
    trainer.train()


def draw(args: Args) -> None:
    run_dir = args.run / "plane"
    run = read_run(run_dir / "run.rrd")
    config = json.loads((run_dir / "config.json").read_text())
    upper, lower = config["upper_line"], config["lower_line"]
    with open(run_dir / "progress.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    snapshots = run.points.sort_values("update")
    # The second iteration over a batch (pi_theta has moved from pi_old) that clips the most.
    second = snapshots[snapshots["pass"] == 1]
    clipped_counts = [np.isin(ids, (PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED)).sum() for ids in second["class_id"]]
    late = second.iloc[int(np.argmax(clipped_counts))]
    advantages, d, classes = (np.asarray(late[name]) for name in ("advantage", "log_ratio", "class_id"))
    figure, (plane, curve) = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1.6, 1]})
    x_extent = max(2.5, float(np.abs(advantages).max()) * 1.1)
    y_extent = max(0.45, float(np.abs(d).max()) * 1.15)
    plane.fill_between([0, x_extent], upper, y_extent, color=colour(CLIP_REGION))
    plane.fill_between([-x_extent, 0], -y_extent, lower, color=colour(CLIP_REGION))
    plane.plot([0, x_extent], [upper, upper], color=colour(CLIP_LINE), lw=1.5)
    plane.plot([-x_extent, 0], [lower, lower], color=colour(CLIP_LINE), lw=1.5)
    plane.axhline(0, color="0.4", lw=0.8)
    plane.axvline(0, color="0.4", lw=0.8)
    for class_id, name in PointClass.NAMES.items():
        chosen = classes == class_id
        if chosen.any():
            plane.scatter(advantages[chosen], d[chosen], s=9, color=colour(CLASS_COLOURS[class_id]),
                          label=f"{name} ({int(chosen.sum())})")  # fmt: skip
    clipped = int(np.isin(classes, (PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED)).sum())
    plane.text(0.02, 0.97, f"generation {int(late['epoch'])}, iteration 2: {d.size} tokens, TRL clips {clipped}\n"
               f"d = log(1 + 0.28) = {upper:+.3f} above, log(1 - 0.2) = {lower:+.3f} below",
               transform=plane.transAxes, va="top", fontsize=8, bbox=LABEL_BOX)  # fmt: skip
    plane.set(xlim=(-x_extent, x_extent), ylim=(-y_extent, y_extent), xlabel="A (group-normalised advantage)",
              ylabel="d = log pi_theta - log pi_old")  # fmt: skip
    plane.legend(loc="lower right", fontsize=7, framealpha=0.9)
    generations = [int(row["epoch"]) for row in rows]
    curve.plot(generations, [float(row["reward_mean"]) for row in rows], color="0.15", lw=1.8, label="mean")
    curve.fill_between(generations, [float(row["reward_min"]) for row in rows],
                       [float(row["reward_max"]) for row in rows], color="0.85", label="min to max")  # fmt: skip
    curve.set(xlabel="generation batch", ylabel="reward: a's in the completion", title="the reward, learnt")
    curve.legend(loc="upper left", fontsize=8)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}: generation {int(late['epoch'])}, {d.size} tokens, {clipped} clipped; "
          f"reward {rows[0]['reward_mean']} -> {rows[-1]['reward_mean']}")  # fmt: skip


def main() -> None:
    args = tyro.cli(Args)
    if not (args.run / "plane" / "run.rrd").exists():
        train(args)
    draw(args)


if __name__ == "__main__":
    main()
