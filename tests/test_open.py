"""``ppg-viz open RUN_DIR``: a finished run folder's epochs and its lab, and bad folders refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppg_viz.serving import wait_for_port_free
from ppg_viz.viser.open_run import RunBrowser

from .conftest import free_port


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("open") / "run"
    done = subprocess.run(
        [sys.executable, "-m", "ppg_viz.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "3",
         "--steps-per-epoch", "400", "--num-envs", "2", "--max-iterations", "12", "--no-viewer", "--no-control-room",
         "--no-robot", "--plane-first-epochs", "2", "--out", str(run_dir)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return run_dir


def test_browses_epochs_from_progress_and_the_recording(finished_run: Path) -> None:
    browser = RunBrowser(finished_run, port=free_port())
    try:
        assert browser.loaded.wait(60)
        assert browser.kept_plane_epochs() == [0, 1], "run.rrd keeps the clouds of the first 2 epochs"
        assert len(browser.returns_plot.data[0]) == 3
        browser.epoch_input.value = 1
        browser.iteration_input.value = 3
        browser.show_epoch()
        assert "**epoch 1**" in browser.epoch_text.content and "iteration 3 of" in browser.epoch_text.content
        assert browser.plane_scene.points_shown >= 1, "the canvas shows the selected snapshot too"
        row = browser.snapshots[(browser.snapshots["epoch"] == 1) & (browser.snapshots["iteration"] == 3)].iloc[0]
        shown = browser.plane.data
        assert int(sum(np.isfinite(column).sum() for column in shown[1:8])) == len(row["advantage"]) == 400
        browser.epoch_input.value = 2
        browser.show_epoch()
        assert "keeps the full cloud of epochs 0, 1" in browser.epoch_text.content
        browser.lab.close()  # its own first load (epoch 0) is done: the next one is ours
        assert browser.lab.load(2) and browser.lab.kept.epoch == 2 and "**epoch 2**" in browser.lab.message.content
    finally:
        browser.stop()
    assert wait_for_port_free("127.0.0.1", browser.port)


def test_a_folder_that_is_not_a_run_is_refused(tmp_path: Path) -> None:
    for folder, fragment in ((tmp_path / "nowhere", "no such run folder"), (tmp_path, "not a ppg-viz run folder")):
        result = subprocess.run([sys.executable, "-m", "ppg_viz.cli", "open", str(folder)], capture_output=True, text=True)
        assert result.returncode == 2 and fragment in result.stderr and result.stderr.count("\n") == 1
