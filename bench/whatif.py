"""The what-if engine's speed: 80 policy iterations of a real 4000-sample batch, with every snapshot's diagnostics.

    python bench/whatif.py --env AntBulletEnv-v0

Records one epoch of a real run (kept batch), then times, side by side: re-running its 80
iterations with every snapshot's statistics (what the lab shows), and a bare loop of the
same 80 forward/backward/Adam steps (the same functions) without diagnostics. Prints both and their ratio.
Both run with the allocator tuned as the ``ppg-viz`` command tunes it
(:mod:`ppg_core.allocator`); ``--glibc-defaults`` leaves it alone, to see that effect.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from ppg_core.allocator import keep_freed_memory
from ppg_core.config import TrainConfig
from ppg_core.networks import GaussianPolicy, adam
from ppg_core.objectives import surrogate_terms
from ppg_core.policy_update import ascent_step
from ppg_core.trainer import Trainer
from ppg_core.whatif import load_kept_epoch, rerun_epoch


def bare_loop(kept, iterations: int) -> float:
    state = kept.state
    policy = GaussianPolicy(state["obs_dim"], state["act_dim"], tuple(state["hidden_sizes"]), -0.5)
    policy.load_state_dict(state["policy"])
    optimizer = adam(policy.parameters(), lr=kept.settings.pi_lr)
    started = time.perf_counter()
    for _ in range(iterations):
        forward = policy.log_prob_pass(state["observations"], state["actions"])
        logp = forward.logp.detach().requires_grad_()
        ascent_step(forward, logp, surrogate_terms("ppg", logp, state["logp_old"], state["advantages"]), optimizer)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="AntBulletEnv-v0")
    parser.add_argument("--iterations", type=int, default=80)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--glibc-defaults", action="store_true", help="leave glibc's allocator as it is (ppg-viz tunes it)"
    )
    args = parser.parse_args()
    tuned = not args.glibc_defaults and keep_freed_memory()
    with tempfile.TemporaryDirectory() as folder:
        run_dir = Path(folder) / "run"
        Trainer(TrainConfig(env=args.env, epochs=1), run_dir=run_dir).run()
        kept = load_kept_epoch(run_dir / "batches" / "epoch_00000.pt")
    lab, bare = [], []
    for _ in range(args.repeats):
        started = time.perf_counter()
        snapshots = rerun_epoch(kept, target_kl=None, max_iterations=args.iterations)
        lab.append(time.perf_counter() - started)
        bare.append(bare_loop(kept, args.iterations))
    assert len(snapshots) == args.iterations + 1
    print(
        f"{args.env}: {kept.samples} samples, {args.iterations} iterations, torch threads {torch.get_num_threads()}, "
        f"allocator {'tuned as ppg-viz runs' if tuned else 'glibc defaults'}, best of {args.repeats}"
    )
    print(f"what-if re-run, every snapshot's diagnostics : {min(lab):.3f} s  (median {statistics.median(lab):.3f})")
    print(f"bare forward/backward/Adam loop             : {min(bare):.3f} s  (median {statistics.median(bare):.3f})")
    print(f"ratio                                       : {min(lab) / min(bare):.2f}")


if __name__ == "__main__":
    main()
