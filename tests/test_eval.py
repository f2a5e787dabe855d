"""ppg-viz eval on a real one-epoch run: deterministic for a seed, both modes, --record, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ppg_core.config import TrainConfig
from ppg_core.trainer import Trainer
from ppg_viz.experiments.commands import EvalCommand, evaluate
from ppg_viz.experiments.eval import evaluate_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("eval") / "run"
    config = TrainConfig(
        env="HopperBulletEnv-v0", steps_per_epoch=200, num_envs=1, num_workers=1, epochs=1, torch_threads=1
    )
    Trainer(config, run_dir=folder).run()
    return folder


def test_eval_is_deterministic_for_a_seed_and_differs_across_seeds(run_dir: Path) -> None:
    first = evaluate_run(run_dir, episodes=3, seed=7, record=0)
    first_csv = (run_dir / "eval.csv").read_text()
    second = evaluate_run(run_dir, episodes=3, seed=7, record=0)
    assert second == first and (run_dir / "eval.csv").read_text() == first_csv
    assert first_csv.splitlines()[0] == "mode,episode,return,length"
    assert [line.split(",")[0] for line in first_csv.splitlines()[1:]] == ["stochastic"] * 3 + ["mean"] * 3
    assert first["stochastic"]["episodes"] == first["mean"]["episodes"] == 3
    assert first["entropy"] == pytest.approx(
        0.5 * math.log(2 * math.pi * math.e) - 0.5, abs=0.05
    )  # log_std_init -0.5, one epoch on
    other = evaluate_run(run_dir, episodes=3, seed=8, record=0)
    assert other["stochastic"]["return_mean"] != first["stochastic"]["return_mean"]


def test_eval_command_records_frames_and_refuses_a_folder_without_checkpoint(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from rerun.chunk import RrdReader

    assert evaluate(EvalCommand(run_dirs=(run_dir,), episodes=1, seed=0, record=1)) == 0
    frames: dict[str, int] = {}
    for chunk in RrdReader(str(run_dir / "eval.rrd")).stream():
        frames[chunk.entity_path.lstrip("/")] = frames.get(chunk.entity_path.lstrip("/"), 0) + chunk.num_rows
    lengths = {row.split(",")[0]: int(row.split(",")[3]) for row in (run_dir / "eval.csv").read_text().splitlines()[1:]}
    for mode in ("stochastic", "mean"):  # one robot frame per step of the episode eval.csv counts
        assert frames[f"eval/{mode}/episode_0/camera"] == lengths[mode] > 0
    empty = tmp_path / "not_a_run"
    empty.mkdir()
    capsys.readouterr()
    assert evaluate(EvalCommand(run_dirs=(run_dir, empty))) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "no checkpoints/last.pt" in lines[0]
    before = (run_dir / "eval.json").read_text()
    for folder, says in ((tmp_path / "missing", "no such folder"), (tmp_path / "a_file", "a file, not a run folder")):
        if says.startswith("a file"):
            folder.write_text("x")
        assert evaluate(EvalCommand(run_dirs=(run_dir, folder))) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and f"eval {folder}: {says}" in lines[0]
    assert (run_dir / "eval.json").read_text() == before  # nothing started, nothing overwritten
