"""Draw the README's labelled advantage-policy plane (``assets/plane_explained.png``).

It loads the real AntBulletEnv-v0 batch that ships with ppg-viz, re-runs its PPG policy
iterations from theta_old without the early stop (``ppg_core.whatif.rerun_epoch``) and draws
one snapshot: every sample at (A-hat, d), coloured by its class under PPG's rule in the
palette both viewers use, the u_b and l_b lines with their clip regions, and the four
quadrants with what each means (docs/algorithms.md, "The advantage-policy plane").

    python docs/plane_figure.py                  # iteration 60, writes assets/plane_explained.png
    python docs/plane_figure.py --iteration 80 --out /tmp/plane.png
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # a file, never a window

import matplotlib.pyplot as plt
import numpy as np
import tyro
from matplotlib.axes import Axes
from matplotlib.lines import Line2D

from ppg_core.plane import PointClass, classify_points
from ppg_core.whatif import load_kept_epoch, rerun_epoch
from ppg_viz.palette import CLASS_COLOURS, CLIP_LINE, CLIP_REGION, Rgba


@dataclass(frozen=True)
class Args:
    """Draw one PPG snapshot of the bundled Ant batch as a labelled plane."""

    batch: Path = Path("assets/demo_batch_ant.pt")
    """A kept epoch (a run folder's ``batches/epoch_XXXXX.pt``, or the bundled demo batch)."""
    iteration: int = 60
    """Which policy iteration's snapshot to draw (0 = before the first step, all d = 0)."""
    out: Path = Path("assets/plane_explained.png")
    """Where the PNG goes."""
    dpi: int = 150
    """Resolution of the PNG."""


LABEL_BOX: dict[str, Any] = {"facecolor": "white", "edgecolor": "none", "alpha": 0.85, "pad": 2}
"""A white box behind every label, so points under it do not hide its text."""


def colour(rgba: Rgba, *, fade: float = 1.0) -> tuple[float, float, float, float]:
    """The palette's 0-255 RGBA as matplotlib's 0-1 floats, its alpha times ``fade``."""
    return (rgba[0] / 255, rgba[1] / 255, rgba[2] / 255, fade * rgba[3] / 255)


def draw_clip_rule(
    axes: Axes, *, upper: float, lower: float, x_min: float, x_max: float, y_min: float, y_max: float
) -> None:
    """PPG's clip (Loss_PPG): u_b on the A >= 0 half, l_b on the A < 0 half, regions shaded."""
    axes.fill_between([0, x_max], upper, y_max, color=colour(CLIP_REGION, fade=0.5), linewidth=0, zorder=0)
    axes.fill_between([x_min, 0], y_min, lower, color=colour(CLIP_REGION, fade=0.5), linewidth=0, zorder=0)
    axes.plot([0, x_max], [upper, upper], color=colour(CLIP_LINE), linewidth=2.5, zorder=3)
    axes.plot([x_min, 0], [lower, lower], color=colour(CLIP_LINE), linewidth=2.5, zorder=3)
    label: dict[str, Any] = {
        "textcoords": "offset points",
        "color": colour(CLIP_LINE),
        "fontsize": 11,
        "fontweight": "bold",
        "bbox": LABEL_BOX,
    }
    axes.annotate(f"u_b = {upper:+.1f}", (x_max, upper), xytext=(-6, 6), ha="right", va="bottom", **label)
    axes.annotate(f"l_b = {lower:+.1f}", (x_min, lower), xytext=(6, -6), ha="left", va="top", **label)


def label_quadrants(axes: Axes) -> None:
    """Name each quadrant in its outer corner, in its own colour, with its meaning and PPG's rule."""
    labels = [
        (PointClass.Q1, (0.98, 0.97), "right", "top", "Q1: good action made likelier\nclipped above u_b"),
        (PointClass.Q2, (0.02, 0.97), "left", "top", "Q2: bad action made likelier\nnever clipped"),
        (PointClass.Q3, (0.02, 0.03), "left", "bottom", "Q3: bad action made rarer\nclipped below l_b"),
        (PointClass.Q4, (0.98, 0.03), "right", "bottom", "Q4: good action made rarer\nnever clipped"),
    ]
    for point_class, position, horizontal, vertical, text in labels:
        axes.text(
            *position, text, transform=axes.transAxes, ha=horizontal, va=vertical, fontsize=10.5,
            color=colour(CLASS_COLOURS[point_class]), fontweight="bold",
            bbox=LABEL_BOX,
        )  # fmt: skip


def draw(args: Args) -> None:
    kept = load_kept_epoch(args.batch)
    snapshots = rerun_epoch(kept, target_kl=None, max_iterations=max(args.iteration, 1))
    snapshot = snapshots[args.iteration]
    advantage = kept.state["advantages"].numpy()
    log_ratio = snapshot.log_ratio.numpy()
    upper, lower = kept.settings.upper, kept.settings.lower
    classes = classify_points(advantage, log_ratio, upper_line=upper, lower_line=lower)

    # The frame holds all but the sparse tails (A-hat reaches -8.9 in this batch), so the
    # crowd near the axis stays readable; the caption says how many points lie outside it.
    x_min, x_max = float(np.quantile(advantage, 0.005)) - 0.3, float(np.quantile(advantage, 0.995)) + 0.3
    y_extent = 1.25 * max(float(np.quantile(np.abs(log_ratio), 0.998)), 1.5 * upper)
    y_min, y_max = -y_extent, y_extent
    outside = int(np.count_nonzero((advantage < x_min) | (advantage > x_max) | (np.abs(log_ratio) > y_extent)))

    figure, axes = plt.subplots(figsize=(9, 6.2))
    draw_clip_rule(axes, upper=upper, lower=lower, x_min=x_min, x_max=x_max, y_min=y_min, y_max=y_max)
    axes.axhline(0, color="0.35", linewidth=0.9, zorder=1)
    axes.axvline(0, color="0.35", linewidth=0.9, zorder=1)
    for point_class, rgba in CLASS_COLOURS.items():
        chosen = classes == point_class
        axes.scatter(advantage[chosen], log_ratio[chosen], s=7, color=colour(rgba), linewidths=0, zorder=2)
    label_quadrants(axes)

    legend = [
        Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            markersize=6,
            color=colour(CLASS_COLOURS[point_class]),
            label=f"{PointClass.NAMES[point_class]} ({int(np.count_nonzero(classes == point_class))})",
        )
        for point_class in CLASS_COLOURS
        if np.any(classes == point_class)
    ]
    axes.legend(
        handles=legend,
        loc="center left",
        bbox_to_anchor=(1.01, 0.5),
        frameon=False,
        fontsize=9.5,
        title="class (count)",
    )
    axes.set_xlim(x_min, x_max)
    axes.set_ylim(y_min, y_max)
    axes.set_xlabel("normalised advantage A-hat", fontsize=11)
    axes.set_ylabel("d = log π(a|s) − log π_old(a|s)   (nats)", fontsize=11)
    axes.set_title(
        f"{kept.env}, epoch {kept.epoch}: {kept.samples} samples after {args.iteration} PPG iterations (no early stop)",
        fontsize=11,
    )
    note = f"{outside} samples beyond the frame are not drawn" if outside else ""
    figure.text(
        0.01, 0.01, f"Pale points are clipped: zero gradient in Loss_PPG. {note}".strip(), fontsize=8.5, color="0.35"
    )
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=args.dpi)
    print(f"{args.out}: iteration {args.iteration}, {outside} points outside the frame")


if __name__ == "__main__":
    draw(tyro.cli(Args))
