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

It also counts the CPU seconds each env step costs over whole epochs (this process with all
its threads, and its env workers, from psutil at every epoch's end), beside raw stepping's
alone and in those parallel processes: ``C`` cores / CPU seconds per step is the most steps/s
the run could make were every core busy all the time, however well its work overlapped. The
gap between that bound and the rate is waiting; a target above the bound needs less work
per step, not more overlap.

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

import psutil
import tyro

from ppg_core import networks
from ppg_core.algorithms import AlgorithmName
from ppg_core.config import TrainConfig, usable_cores
from ppg_core.envs import make_env, quiet_native_output
from ppg_core.records import BaseObserver, EpochRecord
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


@dataclass(frozen=True)
class Raw:
    """One raw-stepping measurement (random actions, one env, one process)."""

    steps_per_second: float
    cpu_secs_per_step: float
    """This process's CPU seconds per step (one thread: the env's)."""


def raw_stepping(env_id: str, steps: int, seed: int = 0) -> Raw:
    env = _random_env(env_id, seed)
    started, cpu_started = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _random_step(env)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
    env.close()
    return Raw(steps / elapsed, cpu / steps)


def _step_for(env_id: str, seconds: float, seed: int, start: Any, rates: Any) -> None:
    """Random-action steps of one env for ``seconds`` from when every process is ready; puts
    its steps/s and CPU seconds per step."""
    env = _random_env(env_id, seed)
    start.wait()
    steps, started, cpu_started = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - started < seconds:
        _random_step(env)
        steps += 1
    rates.put(Raw(steps / (time.perf_counter() - started), (time.process_time() - cpu_started) / steps))
    env.close()


def raw_in_parallel(env_id: str, processes: int, seconds: float = 3.0) -> list[Raw]:
    """Raw stepping in ``processes`` processes at once, over the same seconds: their summed rate
    is what that many env workers can reach at most on this machine (less than ``processes``
    times one alone where cores share a physical core or the host is busy, which shows as
    more CPU per step too)."""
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
    trainer_cpu_secs_per_step: float
    """CPU seconds of the training process (every thread) per env step, over the measured epochs."""
    worker_cpu_secs_per_step: float
    """CPU seconds of the env worker processes per env step (0 in-process)."""


class CpuMeter(BaseObserver):
    """The CPU times of this process and of its children at every epoch's end: the env workers,
    and multiprocessing's resource tracker, which idles."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []

    def on_epoch(self, record: EpochRecord) -> None:
        process = psutil.Process()
        own = process.cpu_times()
        children = 0.0
        for child in process.children(recursive=True):
            try:
                times = child.cpu_times()
            except psutil.NoSuchProcess:
                continue
            children += times.user + times.system
        self.samples.append((own.user + own.system, children))


def train_and_time(config: TrainConfig) -> Training:
    meter = CpuMeter()
    with tempfile.TemporaryDirectory() as folder:
        trainer = Trainer(config, run_dir=Path(folder) / "run", observers=[meter])
        trainer.run()
        with open(Path(folder) / "run" / "timing.csv") as handle:
            rows = list(csv.DictReader(handle))
    measured = rows[1:] if len(rows) > 1 else rows
    # The same epochs as the rates: from the first epoch's end to the last's (a single epoch: all of it).
    (own_first, workers_first), (own_last, workers_last) = (
        (meter.samples[0], meter.samples[-1]) if len(meter.samples) > 1 else ((0.0, 0.0), meter.samples[-1])
    )

    def total(column: str) -> float:
        return sum(float(row[column]) for row in measured)

    steps = len(measured) * config.steps_per_epoch
    return Training(
        epoch_steps_per_second=steps / total("EpochSecs"),
        rollout_steps_per_second=steps / total("RolloutSecs"),
        update_secs_per_epoch=total("UpdateSecs") / len(measured),
        trainer_cpu_secs_per_step=(own_last - own_first) / steps,
        worker_cpu_secs_per_step=(workers_last - workers_first) / steps,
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
    raws: list[float] = []
    raw_cpus: list[float] = []
    parallels: list[float] = []
    parallel_cpus: list[float] = []

    def measure_raw() -> None:
        raw = raw_stepping(args.env, args.raw_steps)
        raws.append(raw.steps_per_second)
        raw_cpus.append(raw.cpu_secs_per_step)
        together = raw_in_parallel(args.env, default.workers)
        parallels.append(sum(process.steps_per_second for process in together))
        parallel_cpus.extend(process.cpu_secs_per_step for process in together)

    measure_raw()
    single = train_and_time(
        TrainConfig(env=args.env, algo=args.algo, epochs=args.epochs, num_envs=1, torch_threads=threads)
    )
    measure_raw()
    vectorised = train_and_time(default)
    measure_raw()
    raw, parallel = sum(raws) / len(raws), sum(parallels) / len(parallels)
    raw_cpu, parallel_cpu = sum(raw_cpus) / len(raw_cpus), sum(parallel_cpus) / len(parallel_cpus)
    cores = usable_cores()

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
    runs = (
        ("1 env in-process", single),
        (f"{default.num_envs} envs on {default.workers} workers (default)", vectorised),
    )
    for name, run in runs:
        print(
            f"{'training, ' + name:45s}: {run.epoch_steps_per_second:8.0f} steps/s  ratio {run.epoch_steps_per_second / raw:.2f}"
            f"  | roll-out alone {run.rollout_steps_per_second:6.0f} steps/s, ratio "
            f"{run.rollout_steps_per_second / raw:.2f} | update {run.update_secs_per_epoch:.2f} s per epoch"
        )
    print(
        f"CPU per env step over whole epochs; raw stepping's: {raw_cpu * 1e3:.3f} ms alone, "
        f"{parallel_cpu * 1e3:.3f} ms in {default.workers} processes at once"
    )
    for name, run in runs:
        total_cpu = run.trainer_cpu_secs_per_step + run.worker_cpu_secs_per_step
        bound = cores / total_cpu  # steps/s were every core busy all the time
        print(
            f"  {name:38s}: trainer {run.trainer_cpu_secs_per_step * 1e3:.3f} ms + workers "
            f"{run.worker_cpu_secs_per_step * 1e3:.3f} ms; every one of {cores} cores busy throughout would give "
            f"{bound:.0f} steps/s, ratio {bound / raw:.2f}"
        )


if __name__ == "__main__":
    main(tyro.cli(Options))
