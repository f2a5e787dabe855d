"""A run killed with SIGKILL at any moment and resumed is the uninterrupted run (issue 11, points 1 and 3).

Each case trains a tiny run uninterrupted, then the same run killed for real in every phase
of an epoch in turn (tests/kill_points.py: the roll-out, the policy iterations, the value
fit, between its progress.csv row and its checkpoint, halfway through writing the
checkpoint, before its rename) and once from outside at a moment of the OS's choosing,
resuming after each kill, and once with one of its env worker processes killed (the run
stops, naming it, and resumes); the resumed run's progress.csv must be byte-identical, its
events.jsonl the same events (less those only a resumed run has), and its final weights and
optimizer states bit-identical. With the envs restarted on resume (as ppg-viz did before the
checkpoint held them), the roll-outs after the first kill differ and this fails; with
events.jsonl kept whole on resume (as before), the events of every epoch a kill cut are
there twice.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ppg_core.config import TrainConfig
from ppg_core.trainer import Trainer

from .conftest import child_pids

HARNESS = Path(__file__).with_name("kill_points.py")
EPOCHS = 6


def run(env: str, run_dir: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(HARNESS), env, str(run_dir), "--epochs", str(EPOCHS), *flags],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def resumed_then_killed(env: str, run_dir: Path, *, worker: bool) -> subprocess.CompletedProcess[str]:
    """Resume, and once the next epoch has begun, SIGKILL the run (or one of its env worker
    processes) from this process, at a moment of the OS's choosing."""
    rows_before = len((run_dir / "progress.csv").read_text().splitlines())
    resumed_before = resumes(run_dir)
    process = subprocess.Popen(
        [sys.executable, str(HARNESS), env, str(run_dir), "--epochs", str(EPOCHS), "--resume"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while resumes(run_dir) == resumed_before:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[1]
        time.sleep(0.01)
    time.sleep(0.1)  # somewhere in the epoch's roll-out or policy iterations
    victim = env_workers(process.pid)[-1] if worker else process.pid
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=60)
    assert len((run_dir / "progress.csv").read_text().splitlines()) <= rows_before + 1
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def env_workers(pid: int) -> list[int]:
    """The env worker processes ``pid`` started (Linux: /proc/<pid>/task/*/children)."""
    found = [child for child in child_pids(pid) if b"multiprocessing" in Path(f"/proc/{child}/cmdline").read_bytes()]
    assert found, "no env worker processes"
    return found


def resumes(run_dir: Path) -> int:
    path = run_dir / "events.jsonl"
    return sum(1 for line in path.read_text().splitlines() if json.loads(line)["kind"] == "resume")


RESUME_ONLY = ("resume", "resume_inexact", "env_worker_died")
"""Event kinds only a killed and resumed run has: each resume says where it resumed (and an
inexact one says why), and the env worker killed from outside is a fault the uninterrupted
run never had. Every other event is the uninterrupted run's, field for field: an event holds
no wall-clock time (update, epoch, iteration, kind, message), so none is left out for that."""


def comparable_events(run_dir: Path) -> list[dict[str, object]]:
    return [event for event in events_of(run_dir) if event["kind"] not in RESUME_ONLY]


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


EVERY_PHASE = ("rollout@1", "policy@1", "value@1", "rows@1", "writing@2", "renaming@2")


@pytest.mark.parametrize(
    ("env", "kills", "from_outside"),
    [
        # The default run kills each env in half the phases, so that every phase is killed
        # once on one of the two simulators; -m slow kills both in every phase.
        ("HopperBulletEnv-v0", ("rollout@1", "value@1", "writing@2"), ("worker",)),
        ("Hopper-v5", ("policy@1", "rows@1", "renaming@2"), ("process",)),
        pytest.param("HopperBulletEnv-v0", EVERY_PHASE, ("process", "worker"), marks=pytest.mark.slow),
        pytest.param("Hopper-v5", EVERY_PHASE, ("process", "worker"), marks=pytest.mark.slow),
    ],
)
def test_a_run_killed_in_every_phase_and_resumed_is_the_uninterrupted_run(
    env: str, kills: tuple[str, ...], from_outside: tuple[str, ...], tmp_path: Path
) -> None:
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert run(env, whole).returncode == 0
    for number, kill in enumerate(kills):
        resuming = ["--resume"] if number else []
        result = run(env, cut, *resuming, "--kill", kill)
        assert result.returncode == -signal.SIGKILL, f"--kill {kill} did not kill: {result.stderr[-2000:]}"
        if kill == "rows@1":
            rows = (cut / "progress.csv").read_text().splitlines()
            assert rows[-1].startswith("1,"), "the kill came after epoch 1's row was written"
        if kill == "writing@2":
            assert (cut / "checkpoints" / "last.pt.tmp").stat().st_size > 0, "a half-written checkpoint is left"
    if "process" in from_outside:
        assert resumed_then_killed(env, cut, worker=False).returncode == -signal.SIGKILL
    if "worker" in from_outside:
        stopped = resumed_then_killed(env, cut, worker=True)
        assert stopped.returncode == 0 and stopped.stdout.strip() == "env_worker_died", stopped.stderr[-2000:]
    result = run(env, cut, "--resume")
    assert result.returncode == 0, result.stderr[-2000:]
    kinds = [json.loads(line)["kind"] for line in (cut / "events.jsonl").read_text().splitlines()]
    assert "resume_inexact" not in kinds
    assert resumes(cut) == len(kills) + len(from_outside)  # after each kill, those from outside included
    assert (cut / "progress.csv").read_bytes() == (whole / "progress.csv").read_bytes()
    events = comparable_events(whole)
    assert {"control", "early_stop"} <= {event["kind"] for event in events}, "the kills cut epochs with events"
    assert comparable_events(cut) == events
    assert_same(final_state(cut), final_state(whole), "last.pt")


def in_process(env: str, epochs: int) -> TrainConfig:
    """A gymnasium env registered in this process: its envs are stepped in-process."""
    return TrainConfig(env=env, seed=4, epochs=epochs, steps_per_epoch=300, num_envs=2, num_workers=1,
                       max_iterations=3, value_iterations=2, robot_every=0, torch_threads=1)  # fmt: skip


def events_of(run_dir: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def test_a_deterministic_gymnasium_env_resumes_exactly_too(tmp_path: Path) -> None:
    Trainer(in_process("Pendulum-v1", 3), run_dir=tmp_path / "whole").run()
    Trainer(in_process("Pendulum-v1", 1), run_dir=tmp_path / "cut").run()
    Trainer(in_process("Pendulum-v1", 3), run_dir=tmp_path / "cut", resume=True).run()
    assert (tmp_path / "cut" / "progress.csv").read_bytes() == (tmp_path / "whole" / "progress.csv").read_bytes()
    resumed = [event for event in events_of(tmp_path / "cut") if event["kind"] == "resume"]
    assert len(resumed) == 1 and "exactly" in str(resumed[0]["message"])


def test_an_env_that_replays_differently_resumes_inexactly_and_says_which(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    Trainer(in_process("TestUnseeded-v0", 1), run_dir=run_dir).run()
    result = Trainer(in_process("TestUnseeded-v0", 2), run_dir=run_dir, resume=True).run()
    assert result.status == "finished" and result.epochs_done == 2
    inexact = [event for event in events_of(run_dir) if event["kind"] == "resume_inexact"]
    assert len(inexact) == 1 and "env 0, 1" in str(inexact[0]["message"]), inexact


def test_a_checkpoint_without_env_state_resumes_as_a_restart_and_says_so(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    Trainer(in_process("Pendulum-v1", 1), run_dir=run_dir).run()
    last = run_dir / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=True)
    for key in ("env_replays", "episode_returns_so_far", "episode_lengths_so_far", "torch_random_state"):
        del state[key]  # as ppg-viz wrote checkpoints before exact resume
    torch.save(state, last)
    assert Trainer(in_process("Pendulum-v1", 2), run_dir=run_dir, resume=True).run().status == "finished"
    inexact = [event for event in events_of(run_dir) if event["kind"] == "resume_inexact"]
    assert len(inexact) == 1 and "holds no env state" in str(inexact[0]["message"])
