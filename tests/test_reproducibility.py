"""The same seed and --num-envs give the same run whatever --num-workers is (issue 11, point 2).

The README's reproducibility statement: results depend on ``--num-envs``, not on
``--num-workers``. Each env acts on its own observation row (:meth:`ppg_core.networks.Actor.act`),
so how the envs are grouped over worker processes cannot round the actions differently.

Why equality, and why it holds on any CPU: the runs compared are on one machine, in one
process's torch and numpy, with one torch thread, and every float operation takes the same
operands in the same order whatever the worker count (each env's action from its own row,
the batch assembled time-major, the same full-batch tensors for the updates). A CPU decides
how its kernels round, not whether two identical computations round alike. Nothing here is
compared with numbers from another machine.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ppg_core.config import TrainConfig
from ppg_core.trainer import Trainer


def train(env: str, workers: int, run_dir: Path) -> tuple[bytes, dict[str, torch.Tensor]]:
    """A tiny headless run: its progress.csv and final policy weights."""
    config = TrainConfig(env=env, seed=11, epochs=2, steps_per_epoch=400, num_envs=4, num_workers=workers,
                         robot_every=0, torch_threads=1)  # fmt: skip
    Trainer(config, run_dir=run_dir).run()
    weights = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)["policy"]
    return (run_dir / "progress.csv").read_bytes(), weights


@pytest.mark.parametrize("env", ["HopperBulletEnv-v0", "Hopper-v5"])
def test_progress_is_byte_identical_for_1_2_and_4_workers(env: str, tmp_path: Path) -> None:
    runs = {workers: train(env, workers, tmp_path / f"w{workers}") for workers in (1, 2, 4)}
    progress, weights = runs[1]
    assert len(progress.splitlines()) == 3, "a header and two epochs"
    for workers, grouping in ((2, "2 envs each"), (4, "1 env each")):
        other_progress, other_weights = runs[workers]
        assert other_progress == progress, f"{workers} workers ({grouping}) differ from 1 worker (4 envs in-process)"
        for name, tensor in weights.items():
            assert torch.equal(other_weights[name], tensor), f"{workers} workers: policy weight {name} differs"
