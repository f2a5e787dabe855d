"""A run killed with SIGKILL at any moment and resumed is the uninterrupted run (issue 11, points 1 and 3).

Each case trains a tiny run uninterrupted, then the same run killed for real in every phase
of an epoch in turn (tests/kill_points.py: the roll-out, the policy iterations, the value
fit, between its progress.csv row and its checkpoint, halfway through writing the
checkpoint, before its rename) and once from outside at a moment of the OS's choosing,
resuming after each kill; the resumed run's progress.csv must be byte-identical and its
final weights and optimizer states bit-identical. With the envs restarted on resume (as
ppg-viz did before the checkpoint held them), the roll-outs after the first kill differ and
this fails.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

HARNESS = Path(__file__).with_name("kill_points.py")
EPOCHS = 4


def run(env: str, run_dir: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(HARNESS), env, str(run_dir), "--epochs", str(EPOCHS), *flags],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def killed_from_outside(env: str, run_dir: Path) -> None:
    """Resume, and SIGKILL the run from this process once its next epoch has begun."""
    rows_before = len((run_dir / "progress.csv").read_text().splitlines())
    process = subprocess.Popen(
        [sys.executable, str(HARNESS), env, str(run_dir), "--epochs", str(EPOCHS), "--resume"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    resumed_before = resumes(run_dir)
    deadline = time.monotonic() + 120
    while resumes(run_dir) == resumed_before:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[1]
        time.sleep(0.01)
    time.sleep(0.3)  # somewhere in the epoch's roll-out or policy iterations
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL
    assert len((run_dir / "progress.csv").read_text().splitlines()) <= rows_before + 1


def resumes(run_dir: Path) -> int:
    path = run_dir / "events.jsonl"
    return sum(1 for line in path.read_text().splitlines() if json.loads(line)["kind"] == "resume")


def final_state(run_dir: Path) -> dict[str, object]:
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    return {key: state[key] for key in ("policy", "value", "policy_optimizer", "value_optimizer", "env_steps")}


def assert_same(left: object, right: object, where: str) -> None:
    if isinstance(left, torch.Tensor):
        assert isinstance(right, torch.Tensor) and torch.equal(left, right), where
    elif isinstance(left, dict):
        assert isinstance(right, dict) and left.keys() == right.keys(), where
        for key in left:
            assert_same(left[key], right[key], f"{where}.{key}")
    elif isinstance(left, list | tuple):
        assert isinstance(right, list | tuple) and len(left) == len(right), where
        for index, (a, b) in enumerate(zip(left, right, strict=True)):
            assert_same(a, b, f"{where}[{index}]")
    else:
        assert left == right, where


@pytest.mark.parametrize("env", ["HopperBulletEnv-v0", "Hopper-v5"])
def test_a_run_killed_in_every_phase_and_resumed_is_the_uninterrupted_run(env: str, tmp_path: Path) -> None:
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert run(env, whole).returncode == 0
    kills = ["rollout@1", "policy@1", "value@1", "rows@1", "writing@2", "renaming@2"]
    for number, kill in enumerate(kills):
        resuming = ["--resume"] if number else []
        result = run(env, cut, *resuming, "--kill", kill)
        assert result.returncode == -signal.SIGKILL, f"--kill {kill} did not kill: {result.stderr[-2000:]}"
        if kill == "rows@1":
            rows = (cut / "progress.csv").read_text().splitlines()
            assert rows[-1].startswith("1,"), "the kill came after epoch 1's row was written"
        if kill == "writing@2":
            assert (cut / "checkpoints" / "last.pt.tmp").stat().st_size > 0, "a half-written checkpoint is left"
    killed_from_outside(env, cut)
    result = run(env, cut, "--resume")
    assert result.returncode == 0, result.stderr[-2000:]
    kinds = [json.loads(line)["kind"] for line in (cut / "events.jsonl").read_text().splitlines()]
    assert "resume_inexact" not in kinds
    assert resumes(cut) == len(kills) + 1  # after each kill, the one from outside included
    assert (cut / "progress.csv").read_bytes() == (whole / "progress.csv").read_bytes()
    assert_same(final_state(cut), final_state(whole), "last.pt")
