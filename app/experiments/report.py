"""``ppg-viz report GRID_DIR``: Table 1, the figures, grid.rrd and report.md in ``GRID_DIR/report/``.

Table 1's cells follow the paper: the return is the mean +/- std over every evaluated episode
of every seed (the stochastic policy, 100 episodes a model), the entropy the mean +/- std over
the seeds' models. Beside them: the paper's own cell where our env is one of its envs, the
mean-action return, and the interquartile mean (IQM) of the seeds' mean returns with a 95%
stratified bootstrap confidence interval (Agarwal et al. 2021, rliable), which the paper did not
report. A grid still running or partly failed reports what is there and lists what is missing.
"""

from __future__ import annotations

import csv
import json
import math
import shlex
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rliable.metrics import aggregate_iqm  # type: ignore[import-untyped]

try:
    from rliable.library import get_interval_estimates  # type: ignore[import-untyped]
except TypeError:  # rliable 1.2 needs arch < 8, and arch 7.2 fails to import under pandas 3 (deprecate_kwarg)
    get_interval_estimates = None

from .figures import RUNAWAY_ALGOS, make_figures
from .grid_plane import PLANE_FILE, read_plane_file
from .grid_recording import write_grid_recording
from .manifest import Manifest, RunKey
from .paper_table import paper_cell

BOOTSTRAP_REPS = 2000
TABLE_COLUMNS = (
    "env", "algo", "seeds", "episodes", "return_mean", "return_std", "mean_action_return_mean",
    "mean_action_return_std", "entropy_mean", "entropy_std", "iqm", "iqm_ci_low", "iqm_ci_high",
    "paper_suite", "paper_return_mean", "paper_return_std", "paper_entropy_mean", "paper_entropy_std",
)  # fmt: skip


def stratified_bootstrap_ci(
    scores: np.ndarray, statistic: Callable[[np.ndarray], float], *, reps: int, seed: int, confidence: float = 0.95
) -> tuple[float, float]:
    """Percentile CI of ``statistic`` over ``scores [runs, tasks]``, resampling runs within each task.

    The same estimator as rliable's ``get_interval_estimates`` (StratifiedBootstrap, percentile),
    used only where rliable's own cannot import (see :data:`CI_ESTIMATOR`).
    """
    rng = np.random.default_rng(seed)
    runs, tasks = scores.shape
    picks = rng.integers(0, runs, size=(reps, runs, tasks))
    samples = np.array([statistic(np.take_along_axis(scores, pick, axis=0)) for pick in picks])
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(samples, [tail, 100 - tail])
    return float(low), float(high)


CI_ESTIMATOR = (
    "rliable's get_interval_estimates (stratified bootstrap, percentile)"
    if get_interval_estimates is not None
    else "a stratified percentile bootstrap written here: rliable's own does not import (its arch < 8 fails under pandas 3)"
)
"""Which estimator gave the IQM's CIs; report.md says it."""


def iqm_ci(seed_means: np.ndarray, *, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> tuple[float, float]:
    """95% CI of the IQM of ``seed_means [seeds, 1]``: rliable's own bootstrap where it imports."""
    if get_interval_estimates is None:
        return stratified_bootstrap_ci(seed_means, aggregate_iqm, reps=reps, seed=seed)
    with warnings.catch_warnings():
        # rliable 1.2 hands arch's bootstrap a random_state, which arch 7 still honours and
        # warns about on every call: a notice to rliable, not to the user reading the report.
        warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
        _, intervals = get_interval_estimates(
            {"run": seed_means},
            lambda scores: np.array([aggregate_iqm(scores)]),
            reps=reps,
            random_state=np.random.RandomState(seed),
        )
    low, high = intervals["run"][:, 0]
    return float(low), float(high)


@dataclass(frozen=True)
class RunData:
    key: RunKey
    progress: pd.DataFrame
    episodes: pd.DataFrame | None
    """eval.csv, or None when the run has not been evaluated."""
    evaluation: dict[str, Any] | None


def read_runs(grid_dir: Path, manifest: Manifest) -> dict[RunKey, RunData]:
    runs = {}
    for key in manifest.spec.run_keys():
        run_dir = key.run_dir(grid_dir)
        progress_path = run_dir / "progress.csv"
        progress = pd.read_csv(progress_path) if progress_path.is_file() else pd.DataFrame()
        has_eval = (run_dir / "eval.csv").is_file() and (run_dir / "eval.json").is_file()
        runs[key] = RunData(
            key,
            progress,
            pd.read_csv(run_dir / "eval.csv") if has_eval else None,
            json.loads((run_dir / "eval.json").read_text()) if has_eval else None,
        )
    return runs


def table_rows(
    runs: dict[RunKey, RunData], spec_envs: tuple[str, ...], spec_algos: tuple[str, ...]
) -> list[dict[str, Any]]:
    """One row per (env, algo) with at least one evaluated run (columns :data:`TABLE_COLUMNS`)."""
    rows = []
    for env in spec_envs:
        for algo in spec_algos:
            evaluated = [
                run for key, run in runs.items() if key.env == env and key.algo == algo and run.episodes is not None
            ]
            if not evaluated:
                continue
            episodes = pd.concat([run.episodes for run in evaluated if run.episodes is not None])
            stochastic = episodes[episodes["mode"] == "stochastic"]["return"].to_numpy()
            mean_action = episodes[episodes["mode"] == "mean"]["return"].to_numpy()
            entropies = np.array([run.evaluation["entropy"] for run in evaluated if run.evaluation is not None])
            seed_means = np.array(
                [
                    [run.episodes[run.episodes["mode"] == "stochastic"]["return"].mean()]
                    for run in evaluated
                    if run.episodes is not None
                ]
            )
            low, high = iqm_ci(seed_means)
            paper = paper_cell(env, algo)
            rows.append(
                {
                    "env": env, "algo": algo, "seeds": len(evaluated), "episodes": int(stochastic.size),
                    "return_mean": float(stochastic.mean()), "return_std": float(stochastic.std()),
                    "mean_action_return_mean": float(mean_action.mean()), "mean_action_return_std": float(mean_action.std()),
                    "entropy_mean": float(entropies.mean()), "entropy_std": float(entropies.std()),
                    "iqm": float(aggregate_iqm(seed_means)), "iqm_ci_low": low, "iqm_ci_high": high,
                    "paper_suite": paper.suite if paper else "",
                    "paper_return_mean": paper.return_mean if paper else math.nan,
                    "paper_return_std": paper.return_std if paper else math.nan,
                    "paper_entropy_mean": paper.entropy_mean if paper else math.nan,
                    "paper_entropy_std": paper.entropy_std if paper else math.nan,
                }
            )  # fmt: skip
    return rows


def _pm(mean: float, std: float, digits: int) -> str:
    return "" if math.isnan(mean) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def table_markdown(rows: list[dict[str, Any]], algos: tuple[str, ...]) -> str:
    """Table 1's layout: a (Reward) and an (Entropy) block, envs as rows, algos as columns, each
    cell "ours (paper: ...)"; then the IQM block."""
    envs = list(dict.fromkeys(row["env"] for row in rows))
    cell = {(row["env"], row["algo"]): row for row in rows}
    header = "| | " + " | ".join(algo.upper() for algo in algos) + " |\n|---|" + "---|" * len(algos) + "\n"
    blocks = []
    for title, key, digits in (("Reward", "return", 1), ("Entropy", "entropy", 2)):
        lines = []
        for env in envs:
            cells = []
            for algo in algos:
                row = cell.get((env, algo))
                if row is None:
                    cells.append("missing")
                    continue
                ours = _pm(row[f"{key}_mean"], row[f"{key}_std"], digits)
                paper = _pm(row[f"paper_{key}_mean"], row[f"paper_{key}_std"], digits)
                cells.append(f"{ours} (paper: {paper})" if paper else ours)
            lines.append(f"| {env} | " + " | ".join(cells) + " |")
        blocks.append(f"**({title})**\n\n" + header + "\n".join(lines) + "\n")
    iqm_lines = [
        f"| {row['env']} | {row['algo'].upper()} | {row['seeds']} | {row['iqm']:.1f} | [{row['iqm_ci_low']:.1f}, {row['iqm_ci_high']:.1f}] |"
        for row in rows
    ]
    blocks.append(
        "**(IQM of the seeds' mean returns, 95% stratified bootstrap CI)**\n\n| env | algo | seeds | IQM | 95% CI |\n|---|---|---|---|---|\n"
        + "\n".join(iqm_lines)
        + "\n"
    )
    return "\n".join(blocks)


def missing_notes(manifest: Manifest, runs: dict[RunKey, RunData]) -> list[str]:
    """What the report leaves out and why: runs not done, failed (with the error), not evaluated."""
    notes = []
    for key, run in runs.items():
        entry = manifest.runs[key.name]
        if entry.state == "failed":
            notes.append(f"{key.name}: failed ({entry.error}); left out of the table and the figures")
        elif entry.state != "done":
            notes.append(f"{key.name}: {entry.state}, {len(run.progress)} epochs so far; curves show what is there")
        elif run.episodes is None:
            notes.append(f"{key.name}: not evaluated (ppg-viz eval {key.run_dir(Path('GRID_DIR'))}); left out of the table")
    return notes


def grid_folder_as_typed(manifest: Manifest, grid_dir: Path) -> str:
    """The grid folder as the user typed it: the ``--out`` of the grid's first command line.

    A report is read on other machines than the one that wrote it, so it names the folder as
    the command that made it did (relative, if that is how it was typed), and every other path
    relative to that folder. A manifest with no recorded command falls back to the folder
    ``report`` was given.
    """
    for command in manifest.commands:
        words = shlex.split(command)
        for index, word in enumerate(words):
            if word == "--out" and index + 1 < len(words):
                return words[index + 1]
            if word.startswith("--out="):
                return word.removeprefix("--out=")
    return str(grid_dir)


def write_report(grid_dir: Path, manifest: Manifest) -> Path:
    """Write ``GRID_DIR/report/`` and return its report.md."""
    out = grid_dir / "report"
    out.mkdir(exist_ok=True)
    runs = read_runs(grid_dir, manifest)
    spec = manifest.spec
    # A run that failed twice is left out of the table and the figures; missing_notes says so.
    kept = {key: run for key, run in runs.items() if manifest.runs[key.name].state != "failed"}
    rows = table_rows(kept, spec.envs, spec.algos)
    with open(out / "table1.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=TABLE_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    table = table_markdown(rows, spec.algos) if rows else "No evaluated run yet: run ppg-viz eval on the grid's runs.\n"
    (out / "table1.md").write_text(table)
    progress = {key: run.progress for key, run in kept.items()}
    runaway = spec.train.get("target_kl") is None
    figures = make_figures(out, progress, runaway=runaway)
    # Each run's latest plane too (its task's plane_latest.npz), so the file is the grid's live view's layout.
    planes = {key: plane for key in kept if (plane := read_plane_file(key.run_dir(grid_dir) / PLANE_FILE)) is not None}
    write_grid_recording(out / "grid.rrd", progress, planes)
    notes = missing_notes(manifest, runs)
    if not set(RUNAWAY_ALGOS) <= set(spec.algos) or not runaway:
        notes.append(
            "Fig. 3 (VPG with n iterations) is missing: it needs a grid with --algos vpg ppg-nclip --target-kl None"
        )
    # The commands as typed (the manifest keeps each grid command line), then eval and report
    # on the same folder: no path of the machine that wrote the report unless the user typed it.
    grid = grid_folder_as_typed(manifest, grid_dir)
    commands = "\n".join([*manifest.commands, f"ppg-viz eval {grid}/runs/*/*/s*", f"ppg-viz report {grid}"])
    text = (
        f"# Report of the grid {grid_dir.resolve().name}\n\n"
        f"Envs {', '.join(spec.envs)}; algos {', '.join(spec.algos)}; seeds {', '.join(map(str, spec.seeds))}.\n\n"
        f"## Commands that produced it\n\n```\n{commands}\n```\n\n"
        "## Table 1: trained model evaluations\n\n"
        "Return: mean ± std over all evaluated episodes of all seeds (stochastic policy); entropy: mean ± std over the "
        "seeds' models, per action dimension. The paper's cells are from its Table 1 (MuJoCo rows are -v2 envs at 20M "
        f"steps, Bullet rows -v0 envs at 4M steps). Also in table1.csv, with the mean-action returns. "
        f"The IQM's 95% CIs come from {CI_ESTIMATOR}.\n\n{table}\n"
        "## Figures\n\n"
        + "".join(f"### {caption}\n\n![{caption}]({path.name})\n\n" for path, caption in figures)
        + f"## The curves in rerun\n\n`report/grid.rrd` in the grid folder (`ppg-viz replay {grid}/report/grid.rrd`): "
        + "every run under runs/<env>/<algo>/s<seed>/{return,entropy,kl}, one view per env and metric.\n\n"
        + "## Missing\n\n"
        + ("".join(f"- {note}\n" for note in notes) if notes else "Nothing: every run is done and evaluated.\n")
    )
    (out / "report.md").write_text(text)
    return out / "report.md"
