"""A test that fails when learning is broken: PPG and PPO balance the pendulum within a few epochs.

A random policy returns about 28 on InvertedPendulumBulletEnv-v0 (one reward per step
balanced); a learning one passes 150 within 12 epochs of 2000 steps (24k env steps).

Another CPU rounds the same seed's run differently, so it follows another trajectory: the
threshold is a property of learning, not of one trajectory. On one machine (2026-12-17), seeds
10000, 1 and 2 of each algorithm reached a best epoch mean of 203 to 554 within the 12 epochs
(first above 150 at epoch 7 to 9), so a CPU that takes this seed elsewhere still passes.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ppg_core.config import TrainConfig
from ppg_core.trainer import Trainer

from .conftest import Recorder

RANDOM_RETURN = 28.0
THRESHOLD = 150.0


@pytest.mark.parametrize("algo", ["ppg", pytest.param("ppo", marks=pytest.mark.slow)])
def test_learns_to_balance(tmp_path: Path, algo: str) -> None:
    recorder = Recorder()
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", algo=algo, epochs=12, steps_per_epoch=2000, num_envs=2)
    Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    means = [epoch.return_mean for epoch in recorder.epochs]
    assert means[0] < RANDOM_RETURN + 10, f"starts near random: {means[0]:.1f}"
    assert max(means) >= THRESHOLD, f"{algo} did not learn: mean returns per epoch {[round(m) for m in means]}"
