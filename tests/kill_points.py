"""A tiny training run that SIGKILLs itself at a chosen moment (tests/test_exact_resume.py).

    python tests/kill_points.py ENV RUN_DIR --epochs N [--resume] [--kill PHASE@EPOCH]

The kill is a real ``SIGKILL`` of this process, sent from inside it at a moment no timer
could pick reliably: a few steps into epoch EPOCH's roll-out (``rollout``), at its third
policy iteration (``policy``), at its second value step (``value``), after its
progress.csv row is written but before its checkpoint (``rows``), halfway through writing
``last.pt.tmp`` (``writing``), or with ``last.pt.tmp`` whole but not yet renamed over
``last.pt`` (``renaming``). The hooks wrap the public functions those phases run through;
the training itself is the real one.

Every run, killed or not, is steered at the start of epoch 1 as a person would from the
control room (:data:`STEER_TARGET_KL`, a tighter early-stop target), so that the epochs the kills cut
write events (a ``control`` event, then ``early_stop`` ones) whose repeats a resume must not
keep. A process that resumes at epoch 1 steers again: its checkpoint is from before the change.
"""

from __future__ import annotations

import argparse
import os
import signal
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppg_core import run_files
from ppg_core.config import TrainConfig
from ppg_core.records import BaseObserver, EpochRecord, IterationRecord, RunInfo
from ppg_core.vector_env import VectorEnv

if TYPE_CHECKING:
    # Imported in main(), not here: each env worker process imports this script as its main
    # module (multiprocessing's spawn), and would load torch for nothing.
    from ppg_core.trainer import Trainer

PHASES = ("rollout", "policy", "value", "rows", "writing", "renaming")
STEER_EPOCH = 1
STEER_TARGET_KL = 0.002
"""Early stops from epoch 1 or 2 on, on both test envs, none before iteration 2 of epoch 1 (the
``policy`` kill's moment); the default 0.015 stops none of these tiny runs' epochs."""


def tiny_config(env: str, epochs: int) -> TrainConfig:
    """Short epochs whose episodes run across epoch ends, in two env worker processes."""
    return TrainConfig(env=env, seed=3, epochs=epochs, steps_per_epoch=240, num_envs=4, num_workers=2,
                       max_iterations=5, value_iterations=3, robot_every=0, torch_threads=1)  # fmt: skip


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


class KillAtIteration(BaseObserver):
    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_iteration(self, record: IterationRecord) -> None:
        if record.epoch == self.epoch and record.iteration == 2:
            die()


class SteerAtEpoch(BaseObserver):
    """Queues :data:`STEER_TARGET_KL` for epoch :data:`STEER_EPOCH`, whether the process gets there by
    training epoch 0 or by resuming at it."""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer

    def on_run_start(self, info: RunInfo) -> None:
        if info.start_epoch == STEER_EPOCH:
            self.trainer.control.update(target_kl=STEER_TARGET_KL)

    def on_epoch(self, record: EpochRecord) -> None:
        if record.epoch == STEER_EPOCH - 1:
            self.trainer.control.update(target_kl=STEER_TARGET_KL)


def arm(trainer: Trainer, phase: str, epoch: int) -> None:
    """Make this process kill itself when ``trainer`` reaches ``phase`` of ``epoch``."""
    if phase == "rollout":
        receive, steps = VectorEnv.receive, [0]

        def receive_then_die(self: VectorEnv) -> Any:
            steps[0] += trainer.epoch == epoch
            if steps[0] == 25:
                die()
            return receive(self)

        VectorEnv.receive = receive_then_die  # type: ignore[method-assign]
    elif phase == "policy":
        trainer.observers.append(KillAtIteration(epoch))
    elif phase == "value":
        step, calls = trainer.value_optimizer.step, [0]

        def step_then_die(*args: Any, **kwargs: Any) -> Any:
            calls[0] += trainer.epoch == epoch
            if calls[0] == 2:
                die()
            return step(*args, **kwargs)

        trainer.value_optimizer.step = step_then_die  # type: ignore[method-assign]
    elif phase == "rows":
        save = run_files.RunFiles.save_checkpoint

        def save_after_rows(self: run_files.RunFiles, *args: Any, **kwargs: Any) -> Path:
            if trainer.epoch == epoch + 1:  # the epoch is counted done before its checkpoint
                die()
            return save(self, *args, **kwargs)

        run_files.RunFiles.save_checkpoint = save_after_rows  # type: ignore[method-assign]
    elif phase == "writing":
        write_all = run_files._write_all

        def write_half(handle: Any, data: bytes) -> None:
            if str(handle.name).endswith("last.pt.tmp") and trainer.epoch == epoch + 1:
                write_all(handle, data[: len(data) // 2])
                os.fsync(handle.fileno())
                die()
            write_all(handle, data)

        run_files._write_all = write_half
    elif phase == "renaming":
        replace = os.replace

        def replace_after_death(source: Any, target: Any) -> None:
            if str(target).endswith("last.pt") and trainer.epoch == epoch + 1:
                die()
            replace(source, target)

        run_files.os.replace = replace_after_death  # type: ignore[assignment]


def main() -> None:
    from ppg_core.trainer import Trainer

    parser = argparse.ArgumentParser()
    parser.add_argument("env")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--epochs", type=int, required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--kill", help="PHASE@EPOCH, PHASE one of " + ", ".join(PHASES))
    arguments = parser.parse_args()
    trainer = Trainer(tiny_config(arguments.env, arguments.epochs), run_dir=arguments.run_dir, resume=arguments.resume)
    trainer.observers.append(SteerAtEpoch(trainer))
    if arguments.kill:
        phase, epoch = arguments.kill.split("@")
        arm(trainer, phase, int(epoch))
    result = trainer.run()
    print(result.status)


if __name__ == "__main__":
    main()
