"""Training throughput against raw simulator stepping, measured side by side in one run.

    python bench/throughput.py --env AntBulletEnv-v0 --epochs 3
    python bench/throughput.py --env AntBulletEnv-v0 --epochs 5 --compare-actors   # numpy against torch acting

Prints steps/s of (1) random actions in one env in this process, (2) our training at the
paper's settings with one env, (3) with the default number of envs and workers, and the
ratios of (2) and (3) to (1): over whole epochs, and over the roll-out phase alone (Algorithm
1, line 4), with the seconds per epoch of the update phase (advantages, policy iterations,
value fit) beside them, from the run's timing.csv. Raw stepping is measured between the
training runs too and averaged, since these machines are noisy; beside each of those, raw
stepping in as many processes at once as the default has workers (3 s): the most those
workers could reach on this machine, less than 2x where two vCPUs share a physical core or
the host is busy.

With ``--compare-actors`` it times instead the two ways the roll-out can act, in alternating
runs of the default set-up: the numpy copy of the policy's layers (what an MLP policy uses)
and the torch module itself under ``torch.inference_mode()`` (what any other policy uses),
and prints their ratio.
"""

from __future__ import annotations

import csv
import multiprocessing as mp
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro

from ppg_core import networks
from ppg_core.algorithms import AlgorithmName
from ppg_core.config import TrainConfig
from ppg_core.envs import make_env, quiet_native_output
from ppg_core.trainer import Trainer


@dataclass(frozen=True)
class Options:
    """Training throughput against raw simulator stepping."""

    env: str = "AntBulletEnv-v0"
    algo: AlgorithmName = "ppg"
    epochs: int = 4
    raw_steps: int = 6000
    """Random-action steps per raw-stepping measurement."""
    torch_threads: int = 1
    """--torch-threads of the training runs (run 1 and 2 one after the other to compare)."""
    compare_actors: bool = False
    """Time numpy acting against torch-module acting (alternating runs) instead."""
    rounds: int = 2
    """Pairs of runs for --compare-actors."""


def _random_env(env_id: str, seed: int) -> Any:
    env = make_env(env_id, 1000)
    with quiet_native_output():
        env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def _random_step(env: Any) -> None:
    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
    if terminated or truncated:
        env.reset()


def raw_steps_per_second(env_id: str, steps: int, seed: int = 0) -> float:
    env = _random_env(env_id, seed)
    started = time.perf_counter()
    for _ in range(steps):
        _random_step(env)
    elapsed = time.perf_counter() - started
    env.close()
    return steps / elapsed


def _step_for(env_id: str, seconds: float, seed: int, start: Any, rates: Any) -> None:
    """Random-action steps of one env for ``seconds`` from when every process is ready; puts its steps/s."""
    env = _random_env(env_id, seed)
    start.wait()
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        _random_step(env)
        steps += 1
    rates.put(steps / (time.perf_counter() - started))
    env.close()


def raw_in_parallel(env_id: str, processes: int, seconds: float = 3.0) -> list[float]:
    """Raw stepping in ``processes`` processes at once, over the same seconds: their sum is what
    that many env workers can reach at most on this machine (less than ``processes`` times one
    alone where cores share a physical core or the host is busy)."""
    context = mp.get_context("spawn")
    start, rates = context.Barrier(processes), context.Queue()
    workers = [
        context.Process(target=_step_for, args=(env_id, seconds, seed, start, rates)) for seed in range(processes)
    ]
    for worker in workers:
        worker.start()
    found = [rates.get(timeout=120) for _ in workers]
    for worker in workers:
        worker.join()
    return found


@dataclass(frozen=True)
class Training:
    """One training run's rates, from its timing.csv (the first epoch skipped: it includes
    starting the worker processes)."""

    epoch_steps_per_second: float
    """Env steps per wall second over whole epochs (roll-out, policy iterations, value fit)."""
    rollout_steps_per_second: float
    """Env steps per wall second of the roll-out phase alone."""
    update_secs_per_epoch: float
    """Advantages, policy iterations and value fit (side by side), per epoch."""


def train_and_time(config: TrainConfig) -> Training:
    with tempfile.TemporaryDirectory() as folder:
        trainer = Trainer(config, run_dir=Path(folder) / "run")
        trainer.run()
        with open(Path(folder) / "run" / "timing.csv") as handle:
            rows = list(csv.DictReader(handle))
    measured = rows[1:] if len(rows) > 1 else rows

    def total(column: str) -> float:
        return sum(float(row[column]) for row in measured)

    steps = len(measured) * config.steps_per_epoch
    return Training(
        epoch_steps_per_second=steps / total("EpochSecs"),
        rollout_steps_per_second=steps / total("RolloutSecs"),
        update_secs_per_epoch=total("UpdateSecs") / len(measured),
    )


def training_steps_per_second(config: TrainConfig) -> float:
    """Env steps per wall second over whole epochs."""
    return train_and_time(config).epoch_steps_per_second


def compare_actors(args: Options) -> None:
    """Default-config training with the roll-out acting in numpy, then through the torch module, alternated."""
    config = TrainConfig(env=args.env, algo=args.algo, epochs=args.epochs, torch_threads=args.torch_threads)
    numpy_layers = networks._numpy_layers
    rates: dict[str, list[float]] = {"numpy": [], "torch": []}
    for _ in range(args.rounds):
        for arm in ("numpy", "torch"):
            # The torch arm: no policy is numpy-evaluable, so Actor.of takes the module path.
            networks._numpy_layers = numpy_layers if arm == "numpy" else (lambda _net: None)  # type: ignore[assignment]
            try:
                rates[arm].append(training_steps_per_second(config))
            finally:
                networks._numpy_layers = numpy_layers
    numpy_rate, torch_rate = (sum(values) / len(values) for values in (rates["numpy"], rates["torch"]))
    print(f"env {args.env}, {config.num_envs} envs on {config.workers} workers, {args.epochs} epochs (first skipped)")
    for arm, values in rates.items():
        print(f"acting in {arm:5s}: {sum(values) / len(values):8.0f} steps/s  (runs: {', '.join(f'{v:.0f}' for v in values)})")
    print(f"torch / numpy: {torch_rate / numpy_rate:.3f}")


def main(args: Options) -> None:
    if args.compare_actors:
        compare_actors(args)
        return
    threads = args.torch_threads
    default = TrainConfig(env=args.env, algo=args.algo, epochs=args.epochs, torch_threads=threads)
    raws, parallels = [], []

    def measure_raw() -> None:
        raws.append(raw_steps_per_second(args.env, args.raw_steps))
        parallels.append(sum(raw_in_parallel(args.env, default.workers)))

    measure_raw()
    single = train_and_time(
        TrainConfig(env=args.env, algo=args.algo, epochs=args.epochs, num_envs=1, torch_threads=threads)
    )
    measure_raw()
    vectorised = train_and_time(default)
    measure_raw()
    raw, parallel = sum(raws) / len(raws), sum(parallels) / len(parallels)

    print(
        f"env {args.env}, algo {args.algo}, {args.epochs} epochs of {default.steps_per_epoch} steps "
        f"(first one skipped), {threads} torch thread(s)"
    )
    print(
        f"raw random-action stepping, 1 env, 1 process : {raw:8.0f} steps/s  (runs: {', '.join(f'{r:.0f}' for r in raws)})"
    )
    print(
        f"raw stepping, {default.workers} processes at once   : {parallel:8.0f} steps/s  ratio {parallel / raw:.2f}"
        f"  (runs: {', '.join(f'{r:.0f}' for r in parallels)}; the most {default.workers} workers can reach here)"
    )
    for name, run in (
        ("training, 1 env in-process", single),
        (f"training, {default.num_envs} envs on {default.workers} workers (default)", vectorised),
    ):
        print(
            f"{name:45s}: {run.epoch_steps_per_second:8.0f} steps/s  ratio {run.epoch_steps_per_second / raw:.2f}"
            f"  | roll-out alone {run.rollout_steps_per_second:6.0f} steps/s, ratio "
            f"{run.rollout_steps_per_second / raw:.2f} | update {run.update_secs_per_epoch:.2f} s per epoch"
        )


if __name__ == "__main__":
    main(tyro.cli(Options))
