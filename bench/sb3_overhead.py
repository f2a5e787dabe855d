"""What the plane callback costs Stable-Baselines3 PPO: wall time of ``model.learn`` with and
without :class:`ppg_viz.sb3.PlaneCallback`, same seed, arms alternated in one run.

Each arm builds a fresh PPO (SB3's defaults: 2048 x 1 samples per roll-out, minibatches of 64,
10 passes) on a Bullet robot and times ``learn(steps)``; the callback's run folder, its
``run.rrd`` compaction at the end included. Torch uses one thread, as ppg-viz's trainer does.

    python bench/sb3_overhead.py                                  # default mode against none, 3 rounds
    python bench/sb3_overhead.py --modes loss/epoch loss/step rollout/epoch rollout/step --rounds 2
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass(frozen=True)
class Args:
    env: str = "HopperBulletEnv-v0"
    steps: int = 3 * 2048
    """Environment steps per arm (3 of SB3's default roll-outs)."""
    rounds: int = 3
    modes: tuple[str, ...] = ("loss/epoch",)
    """Callback modes to time beside no callback: points/every (loss or rollout, epoch or step)."""
    seed: int = 0


def time_learn(args: Args, mode: str | None, folder: Path) -> tuple[float, float]:
    """Wall time and this process's CPU time of ``learn`` (SB3 steps its env in-process: the
    CPU time holds all of it, the callback's recorder threads included, and is steadier than
    wall time on a shared machine)."""
    import gymnasium as gym
    import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet robots)
    from stable_baselines3 import PPO

    from ppg_viz.sb3 import PlaneCallback

    model = PPO("MlpPolicy", gym.make(args.env), seed=args.seed, device="cpu")
    callback = None
    if mode is not None:
        points, every = mode.split("/")
        callback = PlaneCallback(folder / f"{mode.replace('/', '-')}-{time.monotonic_ns()}", points=points, every=every)  # type: ignore[arg-type]
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(args.steps, callback=callback)
    return time.perf_counter() - start, time.process_time() - cpu_start


def main(args: Args) -> None:
    import torch

    torch.set_num_threads(1)
    arms: list[str | None] = [None, *args.modes]
    secs: dict[str | None, list[float]] = {arm: [] for arm in arms}
    cpu: dict[str | None, list[float]] = {arm: [] for arm in arms}
    folder = Path(tempfile.mkdtemp(prefix="ppg-viz-sb3-bench-"))
    try:
        # Warm-up, once per arm: imports (rerun's first load) and the simulator's first start
        # are paid once per process, not per run; they are printed, not counted.
        warm = {arm: time_learn(args, arm, folder)[0] for arm in arms}
        print("warm-up (one-time imports included): " + ", ".join(f"{arm or 'none'} {secs:.2f} s" for arm, secs in warm.items()))
        for round_number in range(args.rounds):
            for arm in arms if round_number % 2 == 0 else arms[::-1]:
                wall, cpu_secs = time_learn(args, arm, folder)
                secs[arm].append(wall)
                cpu[arm].append(cpu_secs)
                print(f"round {round_number + 1} {arm or 'no callback'}: {wall:.2f} s ({cpu_secs:.2f} s CPU)", flush=True)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    base, cpu_base = statistics.median(secs[None]), statistics.median(cpu[None])
    print(f"\n{args.env}, {args.steps} steps per arm, {args.rounds} rounds alternated (medians of learn()):")
    print("| callback | wall time (s) | ratio to none | overhead | CPU time (s) | CPU ratio |")
    print("|---|---|---|---|---|---|")
    print(f"| none | {base:.2f} | 1.000 | | {cpu_base:.2f} | 1.000 |")
    for mode in args.modes:
        median, cpu_median = statistics.median(secs[mode]), statistics.median(cpu[mode])
        print(
            f"| {mode} | {median:.2f} | {median / base:.3f} | {100 * (median / base - 1):+.1f}% "
            f"| {cpu_median:.2f} | {cpu_median / cpu_base:.3f} |"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
