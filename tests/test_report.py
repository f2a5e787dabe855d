"""ppg-viz report on a real two-run grid folder: the table equals eval.csv's numbers, grid.rrd has
one entity per run and metric, missing runs are named, and a non-grid folder is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rliable.metrics import aggregate_iqm

from ppg_core.config import TrainConfig
from ppg_core.trainer import Trainer
from ppg_viz.experiments.commands import ReportCommand, report
from ppg_viz.experiments.eval import evaluate_run
from ppg_viz.experiments.grid_recording import METRICS
from ppg_viz.experiments.manifest import GridSpec, Manifest, shared_train_fields

ENV = "HopperBulletEnv-v0"


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A grid of ppg x seeds 1, 2 and ppo x seed 1 (ppo's seed 2 never ran), trained and evaluated."""
    out = tmp_path_factory.mktemp("report") / "grid"
    flags = TrainConfig(steps_per_epoch=200, num_envs=1, epochs=2)
    spec = GridSpec((ENV,), ("ppg", "ppo"), (1, 2), shared_train_fields(flags))
    manifest = Manifest.new(spec)
    for key in spec.run_keys()[:3]:
        config = spec.config_for(key, key.run_dir(out), resume=False, execution={"num_workers": 1, "torch_threads": 1})
        Trainer(config, run_dir=key.run_dir(out)).run()
        evaluate_run(key.run_dir(out), episodes=3, seed=0, record=0)
        manifest.runs[key.name].state = "done"
    manifest.save(out)
    assert report(ReportCommand(grid_dir=out)) == 0
    return out


def test_table_numbers_equal_those_recomputed_from_eval_csv(grid_dir: Path) -> None:
    table = pd.read_csv(grid_dir / "report" / "table1.csv")
    row = table[(table["env"] == ENV) & (table["algo"] == "ppg")].iloc[0]
    episodes = [pd.read_csv(grid_dir / "runs" / ENV / "ppg" / f"s{seed}" / "eval.csv") for seed in (1, 2)]
    stochastic = np.concatenate([e[e["mode"] == "stochastic"]["return"].to_numpy() for e in episodes])
    assert row["return_mean"] == pytest.approx(stochastic.mean()) and row["return_std"] == pytest.approx(
        stochastic.std()
    )
    seed_means = np.array([[e[e["mode"] == "stochastic"]["return"].mean()] for e in episodes])
    assert row["iqm"] == pytest.approx(aggregate_iqm(seed_means))
    assert row["iqm_ci_low"] <= row["iqm"] <= row["iqm_ci_high"]
    assert (row["seeds"], row["episodes"], row["paper_return_mean"]) == (2, 6, 1850)  # Table 1, Bullet Hopper PPG
    markdown = (grid_dir / "report" / "table1.md").read_text()
    assert f"{stochastic.mean():.1f} ± {stochastic.std():.1f} (paper: 1850.0 ± 780.0)" in markdown


def test_grid_rrd_has_one_entity_per_run_and_metric(grid_dir: Path) -> None:
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path.lstrip("/") for chunk in RrdReader(str(grid_dir / "report" / "grid.rrd")).stream()}
    runs = {f"runs/{ENV}/ppg/s1", f"runs/{ENV}/ppg/s2", f"runs/{ENV}/ppo/s1"}
    assert {e for e in entities if e.startswith("runs/")} == {f"{run}/{metric}" for run in runs for metric in METRICS}


def test_report_names_what_is_missing_and_makes_the_figures(grid_dir: Path) -> None:
    text = (grid_dir / "report" / "report.md").read_text()
    assert f"{ENV}/ppo/s2: queued, 0 epochs so far" in text
    assert "Fig. 3 (VPG with n iterations) is missing" in text
    assert {p.name for p in (grid_dir / "report").glob("*.png")} == {f"return_entropy_{ENV}.png", f"kl_{ENV}.png"}


def test_report_on_a_folder_that_is_not_a_grid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert report(ReportCommand(grid_dir=tmp_path)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "not a grid folder" in lines[0]
    assert not (tmp_path / "report").exists()
    assert report(ReportCommand(grid_dir=tmp_path / "missing")) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "no such folder" in lines[0]
    assert not (tmp_path / "missing").exists()


def test_the_iqm_ci_comes_from_rliable_where_it_imports(grid_dir: Path) -> None:
    from ppg_viz.experiments import report as report_module

    if report_module.get_interval_estimates is None:
        pytest.skip("rliable's get_interval_estimates does not import here (its arch < 8 fails under pandas 3)")
    from rliable.library import get_interval_estimates

    table = pd.read_csv(grid_dir / "report" / "table1.csv")
    row = table[(table["env"] == ENV) & (table["algo"] == "ppg")].iloc[0]
    episodes = [pd.read_csv(grid_dir / "runs" / ENV / "ppg" / f"s{seed}" / "eval.csv") for seed in (1, 2)]
    seed_means = np.array([[e[e["mode"] == "stochastic"]["return"].mean()] for e in episodes])
    _, intervals = get_interval_estimates(
        {"ppg": seed_means},
        lambda scores: np.array([aggregate_iqm(scores)]),
        reps=report_module.BOOTSTRAP_REPS,
        random_state=np.random.RandomState(0),
    )
    assert (row["iqm_ci_low"], row["iqm_ci_high"]) == pytest.approx(tuple(intervals["ppg"][:, 0]))
    assert (
        "The IQM's 95% CIs come from rliable's get_interval_estimates"
        in (grid_dir / "report" / "report.md").read_text()
    )


def test_report_names_the_folder_as_typed_and_no_path_of_this_machine(grid_dir: Path) -> None:
    """A report is read elsewhere: the grid's command as the user typed it, every path relative to it."""
    from ppg_viz.experiments.manifest import load_manifest
    from ppg_viz.experiments.report import write_report

    manifest = load_manifest(grid_dir, what="report")
    manifest.commands.append(f"ppg-viz grid --envs {ENV} --algos ppg ppo --seeds 1-2 --out grids/tiny")
    try:
        text = write_report(grid_dir, manifest).read_text()
    finally:
        assert report(ReportCommand(grid_dir=grid_dir)) == 0  # the fixture's report, as the other tests read it
    assert str(grid_dir.parent) not in text, "an absolute path of the machine that wrote the report"
    assert "ppg-viz eval grids/tiny/runs/*/*/s*\nppg-viz report grids/tiny\n" in text
    assert "ppg-viz replay grids/tiny/report/grid.rrd" in text


def test_the_ci_warns_about_no_librarys_deprecations() -> None:
    """``ppg-viz report`` prints its report's path, not arch's notice to rliable about random_state."""
    import warnings

    from ppg_viz.experiments.report import iqm_ci

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        low, high = iqm_ci(np.array([[1.0], [2.0], [4.0]]), reps=50)
    assert low <= high
    assert not [w for w in caught if issubclass(w.category, FutureWarning | DeprecationWarning)], [
        str(w.message) for w in caught
    ]
