"""The default sink of ``ppg_viz.trl.watch``: the recording in a process of its own (app/trl/process.py).

A user's script (tests/trl_script.py) on the toy task that ends without a goodbye: SIGKILL'd
mid-training, or with an exception out of ``train()``. Every loss call handed over before the
end is in run.rrd, with TRL's logged clip ratios, and run.rrd is whole (compacted, readable).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("trl")

from ppg_viz import trl as plane_trl
from ppg_viz.rerun.rrd import read_run
from ppg_viz.trl import toy

from .conftest import rrd_rows

SCRIPT = Path(__file__).with_name("trl_script.py")


def run_script(
    run_dir: Path, how: str, step: int
) -> tuple[subprocess.CompletedProcess[str], dict[int, dict[str, Any]]]:
    """The script's run; its stdout's JSON lines by step. The pipes end when the recording process
    (which inherits stderr) has ended too, so run.rrd is whole when this returns."""
    result = subprocess.run(
        [sys.executable, str(SCRIPT), str(run_dir), how, str(step)], capture_output=True, text=True, timeout=240
    )
    lines = [json.loads(line) for line in result.stdout.splitlines() if line.startswith('{"')]
    return result, {line["step"]: line for line in lines if "step" in line}


def clip_counts(run_dir: Path) -> list[tuple[float, float, float]]:
    run = read_run(run_dir / "run.rrd")
    points, upper, lower = (
        run.scalar(path)["value"].to_numpy() for path in ("counts/points", "counts/clip_upper", "counts/clip_lower")
    )
    return [(float(p), float(u), float(lo)) for p, u, lo in zip(points, upper, lower, strict=True)]


def assert_logged_counts(counts: list[tuple[float, float, float]], logged: dict[int, dict[str, Any]]) -> None:
    """One snapshot per optimizer step here (no gradient accumulation): snapshot i is step i + 1's."""
    assert logged, "the script logged no step"
    for step, entry in logged.items():
        points, upper, lower = counts[step - 1]
        assert upper / points == pytest.approx(entry["clip_ratio/high_mean"], abs=1e-6)
        assert lower / points == pytest.approx(entry["clip_ratio/low_mean"], abs=1e-6)


def test_a_script_killed_mid_training_keeps_every_call_handed_over(tmp_path: Path) -> None:
    result, logged = run_script(tmp_path / "run", "kill", 3)
    assert result.returncode == -9, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, "the recording side ends quietly when its input ends"
    counts = clip_counts(tmp_path / "run")
    # Steps 1-3 ran their loss; the third call may still have been in the feeder's queue at the kill.
    assert len(counts) in (2, 3) and set(logged) == {1, 2}
    assert_logged_counts(counts, logged)
    progress = (tmp_path / "run" / "progress.csv").read_text().splitlines()
    assert len(progress) == 2, "the generation batch in flight is ended when the input ends"


def test_a_script_whose_training_raises_is_closed_at_exit(tmp_path: Path) -> None:
    result, logged = run_script(tmp_path / "run", "raise", 3)
    assert result.returncode == 1 and "the script's own error at step 3" in result.stderr
    assert result.stderr.count("Traceback") == 1, "the script's own traceback, none from the recording"
    counts = clip_counts(tmp_path / "run")
    assert len(counts) == 3, "closed at exit: every call handed over is recorded"
    assert_logged_counts(counts, logged)


def test_the_budget_path_reduces_on_the_device_and_keeps_trls_counts(tmp_path: Path) -> None:
    """``max_points`` below a micro-batch's tokens: the hook reduces in-process (the path a GPU takes),
    the recording side records the subsample; the counts are still over every token, TRL's."""
    trainer = toy.trainer(tmp_path / "trainer", num_iterations=3, max_steps=3)
    assert plane_trl.watch(trainer, tmp_path / "run", max_points=5) is not None
    trainer.train()
    logged = {entry["step"]: entry for entry in trainer.state.log_history if "clip_ratio/low_mean" in entry}
    counts = clip_counts(tmp_path / "run")
    assert len(counts) == 3 and all(points > 5 for points, _, _ in counts)
    assert_logged_counts(counts, logged)
    run = read_run(tmp_path / "run" / "run.rrd")
    assert all(len(d) == 5 for d in run.points["log_ratio"]), "the points drawn are the budget's subsample"


def test_a_run_folder_that_exists_is_one_line_at_watch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "run").mkdir()
    trainer = toy.trainer(tmp_path / "trainer", max_steps=1)
    with pytest.raises(Exception, match="exists: give a new folder"):
        plane_trl.watch(trainer, tmp_path / "run")


def test_a_recording_that_cannot_write_is_one_line_and_training_goes_on(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    trainer = toy.trainer(tmp_path / "trainer", num_iterations=2, max_steps=3)
    assert plane_trl.watch(trainer, tmp_path / "run") is not None
    (tmp_path / "run" / "run.rrd").mkdir()  # before the recording process, still starting, opens it
    trainer.train()
    assert trainer.state.global_step == 3
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("ppg-viz:")]
    assert len(lines) == 1 and "recording stopped" in lines[0] and "training goes on" in lines[0], lines
    assert "WARN" not in err and "Traceback" not in err, err[-2000:]


def test_two_processes_record_rank_zeros_tokens_and_say_so(tmp_path: Path) -> None:
    """``torch.distributed.run`` with 2 CPU processes (gloo): rank 0 records, the label and the events
    say whose tokens the plane draws, TRL's logged ratios (over both ranks) are kept beside them."""
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",  # a free port of its own
        "--nproc_per_node",
        "2",
        str(SCRIPT),
        str(tmp_path / "run"),
        "end",
        "4",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ppg-viz: recording rank 0's tokens of 2 processes" in result.stderr
    events = (tmp_path / "run" / "events.jsonl").read_text()
    assert '"kind": "rank_zero"' in events and "reduced over every rank" in events
    run = read_run(tmp_path / "run" / "run.rrd")
    assert len(run.scalar("counts/points")) == 4 and len(run.scalar("trl/logged/clip_ratio/high_mean")) == 4
    labels = [text for row in rrd_rows(tmp_path / "run" / "run.rrd", "plane/label", "Points2D:labels") for text in row]
    assert labels and all("rank 0's tokens of 2 processes" in text for text in labels), labels[:2]


def test_plane_epochs_choose_the_generation_batches_whose_clouds_and_tokens_are_kept(tmp_path: Path) -> None:
    from ppg_core.settings import KeepSchedule

    trainer = toy.trainer(tmp_path / "trainer", num_iterations=2, max_steps=8)  # 4 generation batches
    assert (
        plane_trl.watch(trainer, tmp_path / "run", plane_epochs=KeepSchedule(first_epochs=1, every_epochs=2))
        is not None
    )
    trainer.train()
    rrd = tmp_path / "run" / "run.rrd"
    run = read_run(rrd)
    assert sorted(set(run.points["epoch"])) == [0, 2], "clouds of batches 0 and 2 only"
    maps = rrd_rows(rrd, "completions/tokens", "Points2D:class_ids")
    assert len([row for row in maps if row]) == 4, "a token map for each of the 2 snapshots of batches 0 and 2"
    notes = [text for row in rrd_rows(rrd, "completions/note", "Points2D:labels") for text in row]
    assert notes == [f"generation {g}: run.rrd keeps the tokens of batches 0, every 2nd" for g in (1, 3)]


def test_a_stalled_recording_costs_the_script_at_most_its_close_time_and_finishes_later(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import signal

    from ppg_viz.trl import process

    monkeypatch.setattr(process, "CLOSE_SECS", 2.0)
    trainer = toy.trainer(tmp_path / "trainer", num_iterations=2, max_steps=2)
    hook = plane_trl.watch(trainer, tmp_path / "run")
    assert hook is not None
    recording = hook.sink._process
    os.kill(recording.pid, signal.SIGSTOP)  # stalled (swapped out, a stuck disk): it reads nothing
    try:
        trainer.train()  # training's end waits 2 s for it, says so and goes on
    finally:
        os.kill(recording.pid, signal.SIGCONT)
    lines = [line for line in capfd.readouterr().err.splitlines() if line.startswith("ppg-viz:")]
    assert len(lines) == 1 and "still writing after 2 s" in lines[0] and "finishes on its own" in lines[0], lines
    assert recording.wait(timeout=120) == 0
    assert len(clip_counts(tmp_path / "run")) == 2, "everything handed over is recorded once it goes on"
