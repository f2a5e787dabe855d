"""The report's PNG figures (matplotlib, headless), after the paper's Figures 3-6.

- ``return_entropy_<env>.png``: average return (top) and entropy (bottom) against env steps,
  mean over seeds with a +/- one std band, PPG against PPO against VPG (the paper's Figs. 4-5);
- ``kl_<env>.png``: the k1 KL estimate per epoch, PPG against PPO (Fig. 6);
- ``runaway_<env>.png``: VPG against PPG-NCLIP (VPG with n policy iterations), return and KL
  (Fig. 3), from a grid with ppg-nclip runs and ``--target-kl None``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from ppg_core.config import TrainConfig

from .grid_recording import ALGO_COLOURS
from .manifest import RunKey

DEFAULT_TARGET_KL = TrainConfig.target_kl
"""The early stop's threshold the runaway runs switch off, drawn for reference in Fig. 3."""

ALGO_LABELS = {"ppg": "PPG", "ppo": "PPO", "vpg": "VPG", "ppg-nclip": "PPG-NCLIP", "ppo-nclip": "PPO-NCLIP"}


def seed_band(frames: list[pd.DataFrame], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(env steps, mean, std)`` over seeds, per epoch, over the epochs every seed has reached."""
    epochs = min(len(frame) for frame in frames)
    values = np.stack([frame[column].to_numpy(dtype=float)[:epochs] for frame in frames])
    steps = frames[0]["TotalEnvInteracts"].to_numpy(dtype=float)[:epochs]
    return steps, np.nanmean(values, axis=0), np.nanstd(values, axis=0)


def _plot_algos(
    axis,
    progress: dict[RunKey, pd.DataFrame],
    env: str,
    algos: list[str],
    column: str,
    ylabel: str,
    *,
    per_seed: bool = False,
) -> None:
    """Mean over seeds per algo, with a +/- one std band, or (``per_seed``) with each seed's own
    thin line: a runaway starts at a different epoch in each seed, and a band would blur it."""
    for algo in algos:
        frames = [frame for key, frame in progress.items() if key.env == env and key.algo == algo and not frame.empty]
        if not frames:
            continue
        steps, mean, std = seed_band(frames, column)
        colour = np.array(ALGO_COLOURS.get(algo, (120, 120, 120))) / 255
        axis.plot(steps, mean, color=colour, label=f"{ALGO_LABELS.get(algo, algo)} (mean of {len(frames)} seeds)")
        if per_seed:
            for frame in frames:
                axis.plot(frame["TotalEnvInteracts"], frame[column], color=colour, alpha=0.45, linewidth=0.8)
        else:
            axis.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2, linewidth=0)
    axis.set_xlabel("env steps")
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)


RETURN_ENTROPY_ALGOS = ("ppg", "ppo", "vpg")
"""The algorithms the paper's Figs. 4-5 compare (return and entropy against env steps)."""
KL_ALGOS = ("ppg", "ppo")
"""Fig. 6: the KL of PPG against PPO."""
RUNAWAY_ALGOS = ("vpg", "ppg-nclip")
"""Fig. 3: VPG against PPG-NCLIP (VPG with n policy iterations), from runs with --target-kl None."""


def make_figures(out_dir: Path, progress: dict[RunKey, pd.DataFrame], *, runaway: bool) -> list[tuple[Path, str]]:
    """Write every figure the grid's runs allow; returns ``(path, caption)`` pairs."""
    made: list[tuple[Path, str]] = []
    envs = sorted({key.env for key, frame in progress.items() if not frame.empty})
    present = {(key.env, key.algo) for key, frame in progress.items() if not frame.empty}
    for env in envs:
        algos = [algo for algo in RETURN_ENTROPY_ALGOS if (env, algo) in present]
        if algos:
            figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
            _plot_algos(top, progress, env, algos, "AverageEpRet", "average return")
            _plot_algos(bottom, progress, env, algos, "Entropy", "entropy per action dim")
            top.set_title(f"{env}: return and entropy, mean ± std over seeds")
            made.append(
                (_save(figure, out_dir / f"return_entropy_{env}.png"), f"{env}: return and entropy (Figs. 4-5)")
            )
        kl_algos = [algo for algo in KL_ALGOS if (env, algo) in present]
        if kl_algos:
            figure, axis = plt.subplots(figsize=(7, 4))
            _plot_algos(axis, progress, env, kl_algos, "KL", "k1 KL at the last policy step")
            axis.set_title(f"{env}: KL per epoch, " + " against ".join(ALGO_LABELS[a] for a in kl_algos))
            made.append((_save(figure, out_dir / f"kl_{env}.png"), f"{env}: KL per epoch (Fig. 6)"))
        if runaway and {(env, algo) for algo in RUNAWAY_ALGOS} <= present:
            figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
            runaway_algos = list(RUNAWAY_ALGOS)
            _plot_algos(top, progress, env, runaway_algos, "AverageEpRet", "average return", per_seed=True)
            _plot_algos(bottom, progress, env, runaway_algos, "KL", "k1 KL at the last policy step", per_seed=True)
            # KL spans 1e-4 (one VPG step) to hundreds (the runaway), and k1 can dip below 0: symlog shows both.
            bottom.set_yscale("symlog", linthresh=1e-3)
            bottom.axhline(DEFAULT_TARGET_KL, color="black", linestyle="--", linewidth=0.8)
            bottom.annotate(
                f"target KL {DEFAULT_TARGET_KL} (the early stop, off in these runs)",
                (0.01, DEFAULT_TARGET_KL), xycoords=("axes fraction", "data"), fontsize=7, va="bottom",
            )  # fmt: skip
            top.set_title(f"{env}: VPG against VPG with n iterations (PPG-NCLIP)\nthin lines: each seed")
            made.append((_save(figure, out_dir / f"runaway_{env}.png"), f"{env}: VPG with n iterations (Fig. 3)"))
    return made


def _save(figure, path: Path) -> Path:
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
