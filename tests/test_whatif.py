"""The what-if engine: a kept epoch re-run with the run's own settings reproduces the record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ppg_core.config import ConfigError, TrainConfig
from ppg_core.trainer import Trainer
from ppg_core.whatif import load_kept_epoch, rerun_epoch

from .conftest import Recorder


@pytest.fixture(scope="module")
def kept_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("whatif") / "run"
    recorder = Recorder()
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=3, steps_per_epoch=400, num_envs=2, num_workers=1,
                         max_iterations=20, value_iterations=3, batch_first_epochs=1, batch_every_epochs=2)  # fmt: skip
    Trainer(config, run_dir=run_dir, observers=[recorder]).run()
    return run_dir, recorder


def test_kept_epochs_follow_the_budget(kept_run) -> None:
    run_dir, _ = kept_run
    assert sorted(path.name for path in (run_dir / "batches").iterdir()) == ["epoch_00000.pt", "epoch_00002.pt"]


@pytest.mark.parametrize("epoch", [0, 2])
def test_rerun_with_the_runs_own_settings_reproduces_the_snapshots_exactly(kept_run, epoch: int) -> None:
    # Exact on any CPU: the run and its re-run are on this machine, one torch thread, and the
    # re-run repeats the run's computation (same tensors, same functions, same order). A kept
    # epoch from another machine reproduces its record to float rounding only.
    run_dir, recorder = kept_run
    recorded = [record for record in recorder.iterations if record.epoch == epoch]
    kept = load_kept_epoch(run_dir / "batches" / f"epoch_{epoch:05d}.pt")
    assert kept.samples == 400 and kept.epoch == epoch
    again = rerun_epoch(kept)
    assert [snapshot.iteration for snapshot in again] == [record.iteration for record in recorded]
    for snapshot, record in zip(again, recorded, strict=True):
        assert np.array_equal(snapshot.log_ratio.numpy(), record.log_ratio)
        assert snapshot.stats == record.stats
        assert snapshot.early_stop == record.early_stop


def test_a_rerun_does_not_change_the_kept_epoch(kept_run) -> None:
    run_dir, _ = kept_run
    kept = load_kept_epoch(run_dir / "batches" / "epoch_00002.pt")
    first = rerun_epoch(kept, algo="vpg", max_iterations=5)
    rerun_epoch(kept, algo="ppg", target_kl=None, max_iterations=20)
    again = rerun_epoch(kept, algo="vpg", max_iterations=5)
    for one, other in zip(first, again, strict=True):
        assert np.array_equal(one.log_ratio.numpy(), other.log_ratio.numpy()), f"iteration {one.iteration} differs"


def test_what_if_other_rules(kept_run) -> None:
    run_dir, _ = kept_run
    kept = load_kept_epoch(run_dir / "batches" / "epoch_00002.pt")
    unbounded = rerun_epoch(kept, algo="ppg-nclip", target_kl=None, max_iterations=20)
    assert len(unbounded) == 21 and not any(snapshot.early_stop for snapshot in unbounded)
    ratio_weighted = rerun_epoch(kept, algo="ppo-nclip", target_kl=None, max_iterations=20)
    assert len(ratio_weighted) == 21 and not any(snapshot.early_stop for snapshot in ratio_weighted)
    # The first step is VPG's for both (r = 1 at theta_old); PPO-NCLIP's later steps weigh each term by r.
    np.testing.assert_allclose(ratio_weighted[1].log_ratio.numpy(), unbounded[1].log_ratio.numpy(), atol=1e-6)
    assert not np.allclose(ratio_weighted[-1].log_ratio.numpy(), unbounded[-1].log_ratio.numpy(), atol=1e-4)
    tight = rerun_epoch(kept, upper=0.01, lower=-0.01, target_kl=None, max_iterations=20)
    counts = tight[-1].stats.counts
    assert counts.ppg_clip_upper + counts.ppg_clip_lower > 0
    ppo = rerun_epoch(kept, algo="ppo")
    assert np.array_equal(ppo[0].log_ratio.numpy(), unbounded[0].log_ratio.numpy()), "iteration 0 is theta_old for all"
    assert np.all(ppo[0].log_ratio.numpy() == 0.0)


def test_a_missing_or_foreign_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such kept epoch"):
        load_kept_epoch(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not torch")
    with pytest.raises(ConfigError, match="not a readable kept epoch"):
        load_kept_epoch(bad)
