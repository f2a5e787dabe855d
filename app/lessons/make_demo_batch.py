"""Make the bundled demo batch: one kept epoch of a real AntBulletEnv-v0 PPG run.

    python -m ppg_viz.lessons.make_demo_batch [--out assets/demo_batch_ant.pt] [--epoch 2]

Trains PPG with the paper's settings (seed 10000) for ``epoch + 1`` epochs in a temporary
run folder, with no viewer, and copies that epoch's kept batch (``batches/epoch_XXXXX.pt``:
the roll-out, theta_old and the policy optimizer's state before the first step) to ``--out``.
The teaching lessons (:mod:`ppg_viz.lessons.engine`) re-run its policy iterations under the learner's
bounds. A later epoch than 0 is the default so that the value function has had a few fits
and the advantage cloud looks like training's, not like a random policy's.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import tyro

from ppg_core.config import TrainConfig
from ppg_core.run_files import RunFiles
from ppg_core.trainer import Trainer
from ppg_core.whatif import KeptEpoch, load_kept_epoch

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "assets" / "demo_batch_ant.pt"
DEFAULT_EPOCH = 2
SEED = 10000
ENV = "AntBulletEnv-v0"


def demo_config(epoch: int, run_dir: Path) -> TrainConfig:
    """The paper's PPG settings, just long enough to reach ``epoch`` and keep its batch.

    Workers and torch threads are kept at one: they change neither the roll-out (results
    depend on num-envs, not num-workers) nor the settings, and the machine is shared.
    """
    return TrainConfig(
        env=ENV,
        algo="ppg",
        seed=SEED,
        epochs=epoch + 1,
        batch_first_epochs=max(3, epoch + 1),  # the epoch we copy must be a kept one
        out=run_dir,
        num_workers=1,
        torch_threads=1,
    )


def make_demo_batch(out: Path = DEFAULT_OUT, epoch: int = DEFAULT_EPOCH) -> KeptEpoch:
    """Train, copy the kept epoch to ``out`` and return it as loaded back from ``out``."""
    if epoch < 0:
        raise ValueError(f"--epoch must be >= 0, got {epoch}")
    with tempfile.TemporaryDirectory(prefix="ppg-demo-") as folder:
        run_dir = Path(folder) / "run"
        config = demo_config(epoch, run_dir)
        result = Trainer(config, run_dir=run_dir).run()
        if result.status != "finished":
            raise RuntimeError(f"the demo run ended early ({result.status}: {result.reason})")
        kept_path = RunFiles(run_dir).batch_path(epoch)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(kept_path, out)
    # Load it back the way the lessons will, so a broken file fails here, not in the page.
    return load_kept_epoch(out)


def main(out: Path = DEFAULT_OUT, epoch: int = DEFAULT_EPOCH) -> None:
    """Make the bundled demo batch: one kept epoch of a real AntBulletEnv-v0 PPG run.

    Args:
        out: Where to write the kept epoch.
        epoch: Which epoch of the run to keep.
    """
    started = time.perf_counter()
    kept = make_demo_batch(out, epoch)
    size_kb = out.stat().st_size / 1024
    print(
        f"wrote {out}: {kept.env} epoch {kept.epoch}, {kept.samples} samples, "
        f"{size_kb:.0f} KB ({time.perf_counter() - started:.0f} s)"
    )


if __name__ == "__main__":
    tyro.cli(main)
