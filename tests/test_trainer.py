"""A tiny in-process training run: the records, the early stop, the value fit, the run folder."""

from __future__ import annotations

import contextlib
import csv
import math
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ppg_core.algorithms import algorithm
from ppg_core.config import TrainConfig
from ppg_core.plane import PointClass, classify_points
from ppg_core.records import QueuedObserver
from ppg_core.trainer import Trainer
from ppg_core.vector_env import EnvWorkerDied, VectorEnv, VectorStep

from .conftest import Recorder, child_pids

ENV = "InvertedPendulumBulletEnv-v0"


def small(**overrides) -> TrainConfig:
    values = dict(
        env=ENV, epochs=2, steps_per_epoch=400, num_envs=2, num_workers=1, max_iterations=10, value_iterations=5
    )
    values.update(overrides)
    return TrainConfig(**values)


def train(tmp_path: Path, recorder, observers_extra=(), **overrides):
    trainer = Trainer(small(**overrides), run_dir=tmp_path / "run", observers=[recorder, *observers_extra])
    return trainer, trainer.run()


@pytest.mark.parametrize("algo", ["ppg", "ppo", "ppg-nclip"])
def test_snapshots_of_every_iteration(tmp_path: Path, recorder, algo: str) -> None:
    _, result = train(tmp_path, recorder, algo=algo, target_kl=None)
    assert result.status == "finished"
    records = recorder.iterations
    assert [record.update for record in records] == list(range(len(records)))
    for epoch in (0, 1):
        snapshots = [record for record in records if record.epoch == epoch]
        # n steps: a snapshot before each and one after the last, which is the final one.
        assert [record.iteration for record in snapshots] == list(range(11))
        assert [record.final for record in snapshots] == [False] * 10 + [True]
        assert np.all(snapshots[0].log_ratio == 0.0), "iteration 0 is before the first step: all d = 0"
        assert snapshots[0].stats.counts.axis == 400
        assert np.any(snapshots[-1].log_ratio != 0.0)
        assert all(record.batch is snapshots[0].batch for record in snapshots)
    for record in records:
        counts = record.stats.counts
        assert counts.q1 + counts.q2 + counts.q3 + counts.q4 + counts.axis == 400
        assert record.stats.objective == pytest.approx(record.stats.objective_pos + record.stats.objective_neg)
        assert record.stats.mean_d == pytest.approx(-record.stats.kl_k1)
        assert record.stats.kl_k3 >= 0 and record.stats.kl_exact >= 0 and record.stats.kl_exact_reverse >= 0
        assert not record.log_ratio.flags.writeable and not record.advantages.flags.writeable
        # The classes the view will draw agree with the counts of the run's own rule.
        rule = algorithm(algo).clip_rule
        upper, lower = rule.thresholds(record.settings)
        classes = classify_points(record.advantages, record.log_ratio, upper_line=upper, lower_line=lower)
        want_upper, want_lower = counts.clipped(rule)
        assert int((classes == PointClass.Q1_CLIPPED).sum()) == want_upper
        assert int((classes == PointClass.Q3_CLIPPED).sum()) == want_lower
    first = records[0]
    assert first.stats.entropy == pytest.approx(0.9189, abs=1e-4)
    assert abs(float(first.advantages.mean())) < 1e-5 and float(first.advantages.std()) == pytest.approx(1.0, abs=1e-4)
    assert recorder.ended == 1 and len(recorder.epochs) == 2


def test_early_stop_fires_when_k1_exceeds_the_target(tmp_path: Path, recorder) -> None:
    target = 1e-4
    _, result = train(tmp_path, recorder, algo="ppg", target_kl=target, max_iterations=40, value_iterations=7)
    assert result.status == "finished"
    fired = [record for record in recorder.iterations if record.early_stop]
    assert fired, "a target this small must stop the policy loop"
    for record in recorder.iterations:
        before = [
            other for other in recorder.iterations if other.epoch == record.epoch and other.iteration < record.iteration
        ]
        if record.early_stop:
            assert record.stats.kl_k1 > target and record.final
            assert all(other.stats.kl_k1 <= target for other in before)
    for epoch in recorder.epochs:
        stopped = [record for record in fired if record.epoch == epoch.epoch]
        assert epoch.early_stopped == bool(stopped)
        if stopped:
            assert epoch.stop_iteration == stopped[0].iteration < 40
        assert epoch.value_steps == 7, "the value fit runs all its steps, also after an early stop"
        assert epoch.value_loss_after < epoch.value_loss_before
    assert any(event.kind == "early_stop" for event in recorder.events)


def test_vpg_takes_one_step_and_never_stops_early(tmp_path: Path, recorder) -> None:
    _, result = train(tmp_path, recorder, algo="vpg", target_kl=1e-9, max_iterations=None)
    assert result.status == "finished"
    assert [record.iteration for record in recorder.iterations] == [0, 1, 0, 1]
    assert not any(record.early_stop for record in recorder.iterations)
    assert all(epoch.stop_iteration == 1 and not epoch.early_stopped for epoch in recorder.epochs)
    # The post-step snapshot is logged too: VPG's KL is not always ~0 (Spinning Up's trap).
    assert recorder.iterations[1].stats.kl_exact > 0


def test_run_folder_files_and_weights_only_checkpoints(tmp_path: Path, recorder) -> None:
    trainer, _ = train(tmp_path, recorder, checkpoint_every=1)
    run = tmp_path / "run"
    rows = (run / "progress.csv").read_text().splitlines()
    assert rows[0].startswith("Epoch,AverageEpRet,StdEpRet,MaxEpRet,MinEpRet,EpLen")
    assert [row.split(",")[0] for row in rows[1:]] == ["0", "1"]
    timing = list(csv.DictReader((run / "timing.csv").open()))
    assert len(timing) == 2
    for row in timing:  # roll-out and update are parts of the epoch, policy and value fit of the update
        seconds = {name: float(value) for name, value in row.items() if name.endswith("Secs")}
        assert all(value > 0 for value in seconds.values())
        assert seconds["RolloutSecs"] + seconds["UpdateSecs"] <= seconds["EpochSecs"]
        assert max(seconds["PolicySecs"], seconds["ValueSecs"]) <= seconds["UpdateSecs"]
    assert sorted(path.name for path in (run / "checkpoints").iterdir()) == [
        "epoch_00001.pt",
        "epoch_00002.pt",
        "last.pt",
    ]
    state = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert state["epochs_done"] == 2 and state["env"] == ENV
    torch.testing.assert_close(state["policy"]["log_std"], trainer.policy.log_std.detach())
    # Episode returns are raw sums of the env's rewards (InvertedPendulum pays 1 per step).
    for epoch in recorder.epochs:
        np.testing.assert_allclose(epoch.episode_returns, epoch.episode_lengths)


def test_non_finite_observation_stops_cleanly_and_keeps_the_last_checkpoint(tmp_path: Path, recorder) -> None:
    # The env breaks after 150 steps of each env: epoch 0 (100 steps per env) is good, epoch 1 is not.
    config = small(env="TestBrokenObservation-v0", epochs=3, steps_per_epoch=200, num_envs=2)
    trainer = Trainer(config, run_dir=tmp_path / "run", observers=[recorder])
    result = trainer.run()
    assert result.status == "non_finite" and "NaN or inf" in result.reason
    assert result.epochs_done == 1
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert state["epochs_done"] == 1
    assert [event.kind for event in recorder.events][-1] == "nan_guard"
    assert "checkpoints/last.pt keeps epoch 0" in recorder.events[-1].message
    assert recorder.ended == 1


def test_a_stop_in_the_first_epoch_names_no_kept_epoch(tmp_path: Path, recorder) -> None:
    """Before epoch 0 ends nothing is kept: no message says "keeps epoch -1" (it did)."""
    # 200 steps per env: the env breaks at step 151 of epoch 0.
    config = small(env="TestBrokenObservation-v0", epochs=3, steps_per_epoch=400, num_envs=2)
    result = Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    assert result.status == "non_finite" and result.epochs_done == 0
    guard = recorder.events[-1]
    assert guard.kind == "nan_guard" and "no epoch finished, nothing kept" in guard.message, guard.message
    assert "epoch -1" not in guard.message


def test_infinite_reward_is_caught_before_it_reaches_the_policy(tmp_path: Path, recorder) -> None:
    config = small(env="TestBrokenReward-v0", epochs=2, steps_per_epoch=200, num_envs=2)
    result = Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    assert result.status == "non_finite"
    assert all(math.isfinite(record.stats.objective) for record in recorder.iterations)


@dataclass
class SlowViewer(Recorder):
    """A viewer that falls behind whatever the machine's speed: it takes a plane snapshot only once
    the trainer (``trainer_side``, an observer on the trainer's thread) has made five more, or
    after half a second (the trainer waits at an epoch's end while the queue is full)."""

    trainer_side: Recorder = field(default_factory=Recorder)

    def on_iteration(self, record) -> None:
        deadline = time.monotonic() + 0.5
        while len(self.trainer_side.iterations) < record.update + 6 and time.monotonic() < deadline:
            time.sleep(0.001)
        super().on_iteration(record)


def test_a_slow_viewer_drops_plane_snapshots_never_scalars(tmp_path: Path, recorder) -> None:
    slow = SlowViewer(trainer_side=recorder)
    queued = QueuedObserver(slow, max_queued=2)
    train(tmp_path, recorder, observers_extra=[queued], max_iterations=30, target_kl=None)
    assert len(recorder.iterations) == 62
    assert len(slow.epochs) == 2 and slow.ended == 1, "epoch records and the end always arrive"
    assert queued.dropped > 0 and len(slow.iterations) + queued.dropped == 62
    reported = sum(
        int(event.message.split("dropped ")[1].split()[0]) for event in slow.events if event.kind == "dropped_frames"
    )
    assert 0 < reported <= queued.dropped


def test_an_env_worker_that_fails_to_start_stops_the_run_with_its_reason(tmp_path: Path, recorder) -> None:
    """An env registered in this process only: the spawned env workers cannot make it."""
    config = TrainConfig(env="TestUnseeded-v0", epochs=1, steps_per_epoch=200, num_envs=2, num_workers=2,
                         robot_every=0)  # fmt: skip
    result = Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    assert result.status == "env_worker_died" and result.epochs_done == 0
    assert "env worker 0 (TestUnseeded-v0) failed" in result.reason and "nothing to resume" in result.reason
    assert "no epoch finished, nothing kept" in result.reason and "epoch -1" not in result.reason
    assert recorder.ended == 1  # the observers are told the run ended (the live view stops its server)


def test_an_env_worker_that_fails_to_start_leaves_no_worker_behind() -> None:
    """Worker 1's env raises while it starts (gymnasium refuses a negative seed) after worker 0
    is up: worker 0 is ended too, not left to a process that goes on (a reused Ray worker)."""
    before = {process.pid for process in multiprocessing.active_children()}
    with pytest.raises(EnvWorkerDied, match=r"env worker 1 \(Pendulum-v1\) failed: .*Seed must be greater or equal"):
        VectorEnv("Pendulum-v1", 200, [1, 2, -1, 3], workers=2)
    left = [process for process in multiprocessing.active_children() if process.pid not in before]
    assert not left, f"env workers left running: {left}"


def child_processes() -> set[int]:
    """This process's children now (Linux: /proc/<pid>/task/*/children), multiprocessing's
    resource tracker left out (it stays for the whole session once a process was spawned)."""
    found = set()
    for child in child_pids(os.getpid()):
        with contextlib.suppress(OSError):
            if b"resource_tracker" not in Path(f"/proc/{child}/cmdline").read_bytes():
                found.add(child)
    return found


def test_ctrl_c_while_a_worker_is_being_spawned_ends_every_worker(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C that lands inside Process.start (here: right after worker 1's child is spawned)
    is held until the worker is one the vector can end; it was raised inside, losing the child."""
    from multiprocessing import popen_spawn_posix

    launch, launched = popen_spawn_posix.Popen._launch, []

    def launch_then_interrupt(self: Any, process: Any) -> None:
        launch(self, process)
        launched.append(self.pid)
        if len(launched) == 2:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(popen_spawn_posix.Popen, "_launch", launch_then_interrupt)
    # Ctrl-C as a terminal delivers it: a test runner started in the background (nohup, a CI
    # job without a terminal) may have inherited SIGINT ignored, and then nothing would arrive.
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    before = child_processes()
    try:
        with pytest.raises(KeyboardInterrupt):
            VectorEnv("Pendulum-v1", 200, [1, 2, 3, 4], workers=2)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    assert len(launched) == 2
    deadline = time.monotonic() + 10
    while (left := child_processes() - before) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not left, f"worker processes left (not ended, or not reaped): {sorted(left)}"


class Broken(Recorder):
    """An observer with a bug in two of its methods."""

    def on_iteration(self, record) -> None:
        raise ValueError("a plotting bug")

    def on_epoch(self, record) -> None:
        raise KeyError("epoch")


@pytest.mark.parametrize("queued", [False, True])
def test_an_observer_that_raises_is_said_once_and_the_run_goes_on(
    tmp_path: Path, recorder, caplog: pytest.LogCaptureFixture, queued: bool
) -> None:
    broken = QueuedObserver(Broken()) if queued else Broken()
    with caplog.at_level("WARNING"):
        result = Trainer(small(), run_dir=tmp_path / "run", observers=[broken, recorder]).run()
    assert result.status == "finished" and len(recorder.epochs) == 2, "the run and the other observers go on"
    lines = [record.getMessage() for record in caplog.records if "failed in" in record.getMessage()]
    assert sorted(lines) == [
        "observer Broken failed in on_epoch (KeyError: 'epoch'); training goes on without it there",
        "observer Broken failed in on_iteration (ValueError: a plotting bug); training goes on without it there",
    ], "one line per method, however often it raised"
    assert all(record.exc_info is None for record in caplog.records), "no traceback"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_step_packed_for_the_pipe_comes_back_bit_for_bit(dtype) -> None:
    """The wire format holds float32, float64 and bool values exactly: NaN and inf too (the
    roll-out's finite check must still see them), and the simulator state when there is one."""
    rng = np.random.default_rng(5)
    observations = rng.standard_normal((2, 3)).astype(dtype)
    observations[0, 1], observations[1, 2] = np.nan, -np.inf
    for state in (None, rng.standard_normal(7)):
        step = VectorStep(observations, np.array([0.1, -2.5]), np.array([True, False]), np.array([False, True]),
                          observations[::-1].copy(), state)  # fmt: skip
        back = VectorStep.unpacked(b"12345678" + step.packed(), 8, 2, observations[0])
        for name in ("observations", "rewards", "terminated", "truncated", "final_observations"):
            sent, got = getattr(step, name), getattr(back, name)
            assert got.dtype == sent.dtype and got.tobytes() == sent.tobytes(), name
        assert (back.simulator_state is None) == (state is None)
        if state is not None:
            assert back.simulator_state.tobytes() == state.tobytes()


def test_envs_in_workers_step_exactly_as_in_process() -> None:
    """Hopper-v5 (MuJoCo: float64 observations) over the pipe and in-process, same actions."""
    seeds = [11, 12, 13, 14]
    actions = np.random.default_rng(6).uniform(-1, 1, (60, 4, 3)).astype(np.float32)
    steps = []
    for workers in (1, 2):
        with VectorEnv("Hopper-v5", 1000, seeds, workers=workers) as envs:
            steps.append([envs.step(row) for row in actions])
            first = envs.first_observations
        assert first.dtype == np.float64
    for local, piped in zip(*steps, strict=True):
        for name in ("observations", "rewards", "terminated", "truncated", "final_observations"):
            assert getattr(piped, name).tobytes() == getattr(local, name).tobytes(), name
