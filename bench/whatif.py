"""The what-if engine's speed: 80 policy iterations of a real 4000-sample batch, with every snapshot's diagnostics.

    python bench/whatif.py                       # the bundled Ant batch (assets/demo_batch_ant.pt)
    python bench/whatif.py --env AntBulletEnv-v0 # records one epoch of a fresh run first

Times, side by side and best of ``--repeats``: re-running the batch's iterations with every
snapshot's statistics (what the lab shows, :func:`ppg_core.whatif.rerun_epoch`), and a bare
loop of the same forward / objective / backward / Adam steps through the same public
functions without diagnostics. Prints both and their ratio.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from ppg_core.algorithms import algorithm
from ppg_core.config import TrainConfig
from ppg_core.gaussian import gaussian_log_prob
from ppg_core.networks import PolicySpec, adam, build_policy
from ppg_core.trainer import Trainer
from ppg_core.whatif import KeptEpoch, load_kept_epoch, rerun_epoch

DEMO_BATCH = Path(__file__).resolve().parent.parent / "assets" / "demo_batch_ant.pt"


@dataclass(frozen=True)
class Options:
    """Time the what-if re-run against a bare loop of the same steps."""

    batch: Path = DEMO_BATCH
    """A kept epoch (batches/epoch_XXXXX.pt of a run folder)."""
    env: str | None = None
    """Record one epoch of this env instead of reading --batch."""
    iterations: int = 80
    repeats: int = 7


def bare_loop(kept: KeptEpoch, iterations: int) -> float:
    """Seconds for ``iterations`` plain PPG steps from theta_old: no snapshots, no statistics."""
    state = kept.state
    policy = build_policy(PolicySpec.of_state(state), state["obs_dim"], state["act_dim"])
    policy.load_state_dict(state["policy"])
    optimizer = adam(policy.parameters(), lr=kept.settings.pi_lr)
    objective = algorithm("ppg")
    started = time.perf_counter()
    with torch.no_grad():  # pi_old on this machine, as rerun_epoch's iteration 0 has it
        logp_old = policy.log_prob(state["observations"], state["actions"])
    for _ in range(iterations):
        mean, log_std = policy(state["observations"])
        logp = gaussian_log_prob(state["actions"], mean, log_std)
        terms = objective.terms(logp, logp_old, state["advantages"], kept.settings)
        optimizer.zero_grad(set_to_none=True)
        (-terms.mean()).backward()
        optimizer.step()
    return time.perf_counter() - started


def kept_epoch(options: Options, folder: Path) -> KeptEpoch:
    if options.env is None:
        return load_kept_epoch(options.batch)
    run_dir = folder / "run"
    Trainer(TrainConfig(env=options.env, epochs=1), run_dir=run_dir).run()
    return load_kept_epoch(run_dir / "batches" / "epoch_00000.pt")


def main(options: Options) -> None:
    with tempfile.TemporaryDirectory() as folder:
        kept = kept_epoch(options, Path(folder))
    lab, bare = [], []
    for _ in range(options.repeats):
        started = time.perf_counter()
        snapshots = rerun_epoch(kept, target_kl=None, max_iterations=options.iterations)
        lab.append(time.perf_counter() - started)
        bare.append(bare_loop(kept, options.iterations))
    assert len(snapshots) == options.iterations + 1
    print(
        f"{kept.env}: {kept.samples} samples, {options.iterations} iterations, "
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, best of {options.repeats}"
    )
    print(f"what-if re-run, every snapshot's diagnostics : {min(lab):.3f} s  (median {statistics.median(lab):.3f})")
    print(f"bare forward/backward/Adam loop             : {min(bare):.3f} s  (median {statistics.median(bare):.3f})")
    print(f"ratio                                       : {min(lab) / min(bare):.2f}")


if __name__ == "__main__":
    main(tyro.cli(Options))
