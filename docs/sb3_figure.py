"""The README's picture of a real Stable-Baselines3 PPO run in the plane (``assets/sb3_plane.png``).

Trains SB3's PPO with its default hyperparameters on HopperBulletEnv-v0 with
:class:`ppg_viz.sb3.PlaneCallback` (unless the run folder holds a finished run already), then
draws the last kept snapshot: every sample of one pass over a roll-out at (A, d) exactly as
SB3's loss saw them, coloured by class under PPO's rule, PPO's lines d = log(1 +/- eps) with
their clip regions, PPG's u_b and l_b faint for comparison, and the counts SB3 logs beside
those the plane tells apart.

    python docs/sb3_figure.py                       # 100k steps (about 6 minutes on 2 cores), then the PNG
    python docs/sb3_figure.py --run runs/sb3-hopper --out /tmp/sb3.png
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # a file, never a window

import matplotlib.pyplot as plt
import numpy as np
import tyro
from plane_figure import LABEL_BOX, colour

from ppg_core.plane import PointClass, classify_points, ppo_clip_lines
from ppg_core.settings import KeepSchedule
from ppg_viz.palette import CLASS_COLOURS, CLIP_LINE, CLIP_REGION, REFERENCE_LINE
from ppg_viz.rerun.rrd import read_run


@dataclass(frozen=True)
class Args:
    """Train SB3 PPO on a Bullet robot with the plane callback, and draw its last kept snapshot."""

    run: Path = Path("runs/sb3-hopper")
    env: str = "HopperBulletEnv-v0"
    total_steps: int = 100_000
    seed: int = 0
    out: Path = Path("assets/sb3_plane.png")
    dpi: int = 150


def train(args: Args) -> None:
    import gymnasium as gym
    import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet robots)
    import torch
    from stable_baselines3 import PPO

    from ppg_viz.sb3 import PlaneCallback

    torch.set_num_threads(1)
    model = PPO("MlpPolicy", gym.make(args.env), seed=args.seed, device="cpu")
    # Every 10th roll-out keeps its clouds, so the picture can show a late one.
    model.learn(args.total_steps, callback=PlaneCallback(args.run, plane_epochs=KeepSchedule(3, 10)))


def draw(args: Args) -> None:
    run = read_run(args.run / "run.rrd")
    config = json.loads((args.run / "config.json").read_text())
    row = run.points.sort_values("update").iloc[-1]
    advantage, log_ratio = row["advantage"], row["log_ratio"]
    eps = float(config["clip_range"])
    upper, lower = ppo_clip_lines(eps)
    classes = classify_points(advantage, log_ratio, upper_line=upper, lower_line=lower)
    band = int(np.count_nonzero(np.abs(np.exp(log_ratio.astype(np.float32)) - 1) > eps))

    x_min, x_max = float(np.quantile(advantage, 0.005)) - 0.3, float(np.quantile(advantage, 0.995)) + 0.3
    y_extent = 1.25 * max(float(np.quantile(np.abs(log_ratio), 0.998)), 1.5 * upper)
    figure, axes = plt.subplots(figsize=(9, 6.2))
    axes.fill_between([0, x_max], upper, y_extent, color=colour(CLIP_REGION, fade=0.5), linewidth=0, zorder=0)
    axes.fill_between([x_min, 0], -y_extent, lower, color=colour(CLIP_REGION, fade=0.5), linewidth=0, zorder=0)
    axes.plot([0, x_max], [upper, upper], color=colour(CLIP_LINE), linewidth=2.5, zorder=3)
    axes.plot([x_min, 0], [lower, lower], color=colour(CLIP_LINE), linewidth=2.5, zorder=3)
    ppg_upper, ppg_lower = float(config["ppg_upper"]), float(config["ppg_lower"])
    axes.plot([0, x_max], [ppg_upper] * 2, color=colour(REFERENCE_LINE), linewidth=1.2, linestyle="--", zorder=3)
    axes.plot([x_min, 0], [ppg_lower] * 2, color=colour(REFERENCE_LINE), linewidth=1.2, linestyle="--", zorder=3)
    label = {"textcoords": "offset points", "fontsize": 10, "bbox": LABEL_BOX}
    axes.annotate(f"PPO: d = log(1 + {eps:g})", (x_max, upper), xytext=(-6, 6), ha="right", va="bottom",
                  color=colour(CLIP_LINE), fontweight="bold", **label)  # fmt: skip
    axes.annotate(f"PPO: d = log(1 - {eps:g})", (x_min, lower), xytext=(6, -6), ha="left", va="top",
                  color=colour(CLIP_LINE), fontweight="bold", **label)  # fmt: skip
    axes.annotate(f"PPG's u_b = {ppg_upper:+.1f} (faint)", (0, ppg_upper), xytext=(6, 4), ha="left", va="bottom",
                  color="0.45", **label)  # fmt: skip
    axes.axhline(0, color="0.35", linewidth=0.9, zorder=1)
    axes.axvline(0, color="0.35", linewidth=0.9, zorder=1)
    for point_class, rgba in CLASS_COLOURS.items():
        chosen = classes == point_class
        axes.scatter(advantage[chosen], log_ratio[chosen], s=6, color=colour(rgba), linewidths=0, zorder=2)
    clipped = int(np.count_nonzero((classes == PointClass.Q1_CLIPPED) | (classes == PointClass.Q3_CLIPPED)))
    legend = [
        plt.Line2D([], [], marker="o", linestyle="", markersize=6, color=colour(CLASS_COLOURS[point_class]),
                   label=f"{PointClass.NAMES[point_class]} ({int(np.count_nonzero(classes == point_class))})")
        for point_class in CLASS_COLOURS
        if np.any(classes == point_class)
    ]  # fmt: skip
    axes.legend(handles=legend, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False, fontsize=9.5,
                title="class (count)")  # fmt: skip
    axes.set_xlim(x_min, x_max)
    axes.set_ylim(-y_extent, y_extent)
    axes.set_xlabel("A, normalised per minibatch as SB3's loss used it", fontsize=11)
    axes.set_ylabel("d = log π(a|s) − log π_old(a|s)   (nats)", fontsize=11)
    axes.set_title(
        f"SB3 PPO on {config['env']}: roll-out {int(row['epoch'])} (env step {int(row['env_steps'])}), "
        f"pass {int(row['pass']) + 1} of {config['n_epochs']}, {advantage.size} samples",
        fontsize=11,
    )
    figure.text(
        0.01, 0.01,
        f"SB3's clip_fraction counts {band} samples outside |r - 1| > {eps:g}; PPO's min() clips {clipped} of them "
        "(pale: Q1 above, Q3 below its lines).\nThe other "
        f"{band - clipped}, Q2 and Q4 points outside the band, keep their gradient.",
        fontsize=8, color="0.35",
    )  # fmt: skip
    figure.tight_layout(rect=(0, 0.05, 1, 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=args.dpi)
    print(f"{args.out}: roll-out {int(row['epoch'])}, pass {int(row['pass'])}: {band} outside the band, {clipped} clipped")


if __name__ == "__main__":
    arguments = tyro.cli(Args)
    progress = arguments.run / "progress.csv"
    if not arguments.run.exists():
        train(arguments)
    elif int(progress.read_text().splitlines()[-1].split(",")[1]) < arguments.total_steps - 2048:
        raise SystemExit(f"{arguments.run} holds an unfinished run: remove it and run this again")
    draw(arguments)
