"""CleanRL's ``ppo_continuous_action.py`` with docs/integrations.md's four lines (tests/cleanrl_loop.py).

The tests check the recording against what the loop itself computed, bit for bit (one
process, the same float32 values: any CPU), and that a script which never closes its logger,
or is interrupted mid-pass, keeps in run.rrd everything it told.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ppg_viz.rerun.rrd import read_run

from .cleanrl_loop import ITERATIONS, NUM_ENVS, NUM_MINIBATCHES, NUM_STEPS, UPDATE_EPOCHS, cleanrl_ppo


@pytest.fixture(scope="module")
def cleanrl_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cleanrl") / "run"
    seen: dict[str, list] = {"pairs": [], "clipfracs": []}
    cleanrl_ppo(run_dir, seen)
    return read_run(run_dir / "run.rrd"), seen, run_dir


def test_one_snapshot_per_epoch_holding_what_the_loss_used(cleanrl_run) -> None:
    run, seen, _ = cleanrl_run
    per_pass = NUM_MINIBATCHES
    assert len(run.points) == ITERATIONS * UPDATE_EPOCHS
    for number, (_, row) in enumerate(run.points.sort_values("update").iterrows()):
        steps = seen["pairs"][number * per_pass : (number + 1) * per_pass]
        indices = np.concatenate([inds for inds, _, _ in steps])
        order = np.argsort(indices)
        assert np.array_equal(indices[order], np.arange(NUM_ENVS * NUM_STEPS)), "a pass sees every sample once"
        np.testing.assert_array_equal(row["advantage"], torch.cat([a for _, a, _ in steps]).numpy()[order])
        np.testing.assert_array_equal(row["log_ratio"], torch.cat([d for _, _, d in steps]).numpy()[order])
        assert row["epoch"] == number // UPDATE_EPOCHS and row["pass"] == number % UPDATE_EPOCHS


def test_first_step_is_on_the_axis_and_the_band_count_is_cleanrls_clipfrac(cleanrl_run) -> None:
    run, seen, run_dir = cleanrl_run
    health = run.scalar("health/max_abs_d_first_step")["value"].to_numpy()
    assert np.all(health < 1e-6), health
    band = run.scalar("counts/outside_band")
    for rollout, clipfrac in enumerate(seen["clipfracs"]):
        ours = band[band["epoch"] == rollout]["value"].sum() / (UPDATE_EPOCHS * NUM_ENVS * NUM_STEPS)
        assert ours == pytest.approx(clipfrac, abs=1e-6)
    returns = run.scalar("epoch/return/mean")
    # Pendulum's 200-step episodes end during the second roll-out's collection: they are its.
    assert list(returns["epoch"]) == [1] and returns["value"].iloc[0] < 0
    assert '"source": "cleanrl"' in (run_dir / "config.json").read_text()


def run_script(run_dir: Path, told: Path, *wait_at: int) -> subprocess.Popen[bytes]:
    # SIGINT at its default, as a terminal's foreground job has it (a test run started in the
    # background hands its children an ignored SIGINT).
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("cleanrl_loop.py")), str(run_dir), str(told), *map(str, wait_at)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip


def told_passes(told: Path) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """(roll-out, pass, indices, d) of every pass the script told, in order (a cut pass too)."""
    passes: dict[tuple[int, int], list[dict]] = {}
    for line in told.read_text().splitlines():
        call = json.loads(line)
        if "pass" in call:
            passes.setdefault((call["rollout"], call["pass"]), []).append(call)
    return [
        (rollout, number, np.concatenate([call["indices"] for call in calls]),
         np.concatenate([np.asarray(call["log_ratio"], np.float32) for call in calls]))
        for (rollout, number), calls in passes.items()
    ]  # fmt: skip


def assert_recording_holds(run_dir: Path, passes: list[tuple[int, int, np.ndarray, np.ndarray]], rollouts: int) -> None:
    run = read_run(run_dir / "run.rrd")
    snapshots = run.points.sort_values("update")
    assert [(row["epoch"], row["pass"]) for _, row in snapshots.iterrows()] == [(r, p) for r, p, _, _ in passes]
    for (_, row), (_, _, indices, d) in zip(snapshots.iterrows(), passes, strict=True):
        np.testing.assert_array_equal(row["log_ratio"], d[np.argsort(indices)])  # the logger keeps sample order
    progress = (run_dir / "progress.csv").read_text().splitlines()[1:]
    assert [int(line.split(",")[0]) for line in progress] == list(range(rollouts))
    assert sorted(set(run.scalar("epoch/stop_iteration")["epoch"])) == list(range(rollouts))


def test_a_script_that_never_closes_keeps_every_rollout(tmp_path: Path) -> None:
    run_dir, told = tmp_path / "run", tmp_path / "told.jsonl"
    script = run_script(run_dir, told)
    output, _ = script.communicate(timeout=240)
    assert script.returncode == 0, output.decode()
    passes = told_passes(told)
    assert len(passes) == ITERATIONS * UPDATE_EPOCHS
    assert_recording_holds(run_dir, passes, ITERATIONS)


def test_ctrl_c_mid_pass_keeps_everything_told_before_it(tmp_path: Path) -> None:
    run_dir, told = tmp_path / "run", tmp_path / "told.jsonl"
    script = run_script(run_dir, told, 1, 1, 1)  # roll-out 1, its second pass, after 2 of its 4 steps
    deadline = time.monotonic() + 240
    while not told.with_suffix(".waiting").exists():
        assert script.poll() is None and time.monotonic() < deadline, script.stdout.read().decode()  # type: ignore[union-attr]
        time.sleep(0.2)
    script.send_signal(signal.SIGINT)
    output, _ = script.communicate(timeout=120)
    assert script.returncode != 0 and b"KeyboardInterrupt" in output, output.decode()
    passes = told_passes(told)
    assert [(r, p, indices.size) for r, p, indices, _ in passes][-2:] == [(1, 0, 256), (1, 1, 128)]
    assert_recording_holds(run_dir, passes, 2)  # the cut pass is a snapshot of what it saw
