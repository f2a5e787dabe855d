"""The paper's Algorithm 1 for VPG, PPO, PPG, PPG-NCLIP and PPO-NCLIP, handing records to observers.

The five algorithms share everything here; they differ only in their row of
:data:`ppg_core.algorithms.ALGORITHMS` (objective, clip rule, iteration count, early stop).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ppg_core.algorithms import algorithm
from ppg_core.checkpoints import (
    EnvPosition,
    Learners,
    Progress,
    checkpoint_state,
    kept_epoch_state,
    restore_checkpoint,
)
from ppg_core.config import TrainConfig
from ppg_core.control import Control
from ppg_core.envs import DEFAULT_TOTAL_STEPS, env_family, env_spaces
from ppg_core.epoch_batch import TrainingBatch, prepare_batch
from ppg_core.epoch_update import epoch_record, timed_value_fit
from ppg_core.networks import GaussianPolicy, ValueFunction, adam, build_policy, set_learning_rate
from ppg_core.policy_update import PolicyUpdate, Snapshot, as_numpy, policy_iterations
from ppg_core.producers import package_versions, trainer_producer
from ppg_core.records import (
    EventKind,
    EventRecord,
    IterationRecord,
    Observer,
    RunInfo,
    Settings,
)
from ppg_core.rollout import EpisodeTracker, NonFiniteError, collect_rollout
from ppg_core.run_envs import new_envs, start_envs
from ppg_core.run_events import RunEvents
from ppg_core.run_files import RunFiles, RunFolderError
from ppg_core.vector_env import EnvWorkerDied, VectorEnv

logger = logging.getLogger(__name__)

RunStatus = Literal["finished", "stopped", "non_finite", "env_worker_died", "run_folder"]


@dataclass(frozen=True)
class RunResult:
    status: RunStatus
    epochs_done: int
    run_dir: Path
    reason: str = ""


class TrainerState:
    """What a :class:`Trainer` holds between epochs, and how it tells of it: its networks'
    optimizers, what a checkpoint saves and restores, and its observers and events."""

    config: TrainConfig
    policy: GaussianPolicy
    value: ValueFunction
    settings: Settings
    files: RunFiles
    events: RunEvents
    epoch: int
    update: int
    env_steps: int
    episodes_started: np.ndarray | None
    env_position: EnvPosition | None
    _optimizers: concurrent.futures.Future[tuple[torch.optim.Adam, torch.optim.Adam]]

    @property
    def policy_optimizer(self) -> torch.optim.Adam:
        return self._optimizers.result()[0]

    @property
    def value_optimizer(self) -> torch.optim.Adam:
        return self._optimizers.result()[1]

    # ---- checkpoints -----------------------------------------------------------------------

    @property
    def learners(self) -> Learners:
        return Learners(self.policy, self.value, self.policy_optimizer, self.value_optimizer)

    @property
    def progress(self) -> Progress:
        return Progress(self.epoch, self.update, self.env_steps, self.episodes_started, self.env_position)

    def _restore(self) -> None:
        progress, self.settings = restore_checkpoint(
            self.files.load_checkpoint(), self.config, self.learners, run_dir=self.files.run_dir
        )
        self.epoch, self.update, self.env_steps = progress.epochs_done, progress.updates_done, progress.env_steps
        self.episodes_started = progress.episodes_started
        self.env_position = progress.envs

    # ---- telling observers (:class:`ppg_core.run_events.RunEvents`) --------------------------

    def _tell(self, method: str, *record: object) -> None:
        self.events.tell(method, *record)

    def _event(self, kind: EventKind, message: str, iteration: int = 0, *, epoch: int | None = None) -> None:
        self.events.event(EventRecord(self.update, self.epoch if epoch is None else epoch, iteration, kind, message))

    def note(self, kind: EventKind, message: str) -> None:
        """Record an event that happened to a part of the app (a lost live view), from any
        thread: it joins the run's events between epochs, and at the run's end."""
        self.events.note(kind, message)

    def _record_notes(self) -> None:
        for kind, message in self.events.take_notes():
            self._event(kind, message)

    def kept(self) -> str:
        """What the run folder keeps for ``--resume``, said in words (for a stop's message).

        Before the first epoch ended there is no checkpoint, so naming a kept epoch
        (``epoch -1``) would be false, and ``--resume`` would refuse the folder.
        """
        if self.epoch == 0:
            return "no epoch finished, nothing kept (nothing to resume: start it again with a new --out)"
        return f"checkpoints/last.pt keeps epoch {self.epoch - 1}"


class Trainer(TrainerState):
    """Runs one training run in a run folder. Create it, then call :meth:`run`.

    Args:
        config: validated TrainConfig.
        run_dir: the run folder (new and empty, or an existing run when ``resume``).
        observers: told about the run (see :class:`ppg_core.records.Observer`).
        control: lets another thread pause, step and steer the run.
        resume: continue from ``run_dir``'s last checkpoint.
    """

    def __init__(
        self,
        config: TrainConfig,
        *,
        run_dir: Path | str,
        observers: Sequence[Observer] = (),
        control: Control | None = None,
        resume: bool = False,
    ) -> None:
        config.validate()
        self.config = config
        self.observers = list(observers)
        self.control = control if control is not None else Control()
        self.versions = package_versions()
        self.total_epochs = config.total_epochs(DEFAULT_TOTAL_STEPS[env_family(config.env)])
        spaces = env_spaces(config.env)
        self.obs_dim, self.act_dim = spaces.obs_dim, spaces.act_dim
        self.settings = config.settings
        self.epoch = 0
        self.update = 0
        self.env_steps = 0
        self.episodes_started: np.ndarray | None = None
        self.env_position: EnvPosition | None = None

        run_dir = Path(run_dir)
        self._starting_envs: VectorEnv | None = None
        if not resume:
            self.files = RunFiles.create(run_dir, config, self.versions)
            # The env workers make their envs while this process builds its networks.
            self._starting_envs = new_envs(config, self.epoch, wait=False)
        try:
            torch.manual_seed(config.seed)
            self.policy = build_policy(config.policy_spec, self.obs_dim, self.act_dim)
            self.value = ValueFunction(self.obs_dim, config.hidden_sizes, config.activation)
            self._optimizers = build_optimizers(config, self.policy, self.value)
            if resume:
                self.files = RunFiles(run_dir)
                self._restore()
                self.files.truncate_to(self.epoch)
                self.files.write_config(config, self.versions)
        except BaseException:
            if self._starting_envs is not None:
                self._starting_envs.close()
            raise
        self.resumed = resume
        self.control.attach(self.settings)
        self.events = RunEvents(self.observers, self.files)

    # ---- the loop --------------------------------------------------------------------------

    def run(self) -> RunResult:
        """Train until the last epoch, a stop request, or a NaN; returns how it ended."""
        config = self.config
        torch.set_num_threads(config.torch_threads)
        info = RunInfo(
            config=config.to_dict(),
            producer=trainer_producer(config.algo, self.versions.get("ppg-viz", "unknown")),
            algo=config.algo,
            env_id=config.env,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            total_epochs=self.total_epochs,
            start_epoch=self.epoch,
            run_dir=str(self.files.run_dir),
            versions=self.versions,
            settings=self.settings,
        )
        self._tell("on_run_start", info)
        envs: VectorEnv | None = None
        status: RunStatus = "finished"
        reason = ""
        started = time.perf_counter()
        value_fitter = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="value-fit")
        try:
            # In here: a worker that dies starting is said like any other.
            starting, self._starting_envs = self._starting_envs, None
            envs, tracker = start_envs(
                self.config, epoch=self.epoch, env_steps=self.env_steps, position=self.env_position,
                episodes_started=self.episodes_started, starting=starting, resumed=self.resumed, event=self._event,
            )  # fmt: skip
            observations = envs.first_observations
            while self.epoch < self.total_epochs:
                self._apply_control()
                self.control.wait_at("epoch")
                if self.control.stop_requested:
                    status, reason = "stopped", "stop requested"
                    break
                observations = self._run_epoch(envs, observations, tracker, started, value_fitter)
                if self.control.stop_requested:
                    status, reason = "stopped", "stop requested"
                    break
        except NonFiniteError as error:
            status, reason = "non_finite", str(error)
            with contextlib.suppress(RunFolderError):  # the reason is said either way
                self._event("nan_guard", f"{error}; stopped, {self.kept()}")
        except EnvWorkerDied as error:
            # The run cannot go on without its envs; the epoch in flight is lost, the checkpoint is not.
            status, reason = "env_worker_died", f"{error}; stopped, {self.kept()}"
            with contextlib.suppress(RunFolderError):
                self._event("env_worker_died", reason)
        except RunFolderError as error:
            # The folder cannot be written, so no event (events.jsonl is in it): the reason is the line.
            status, reason = "run_folder", str(error)
        finally:
            value_fitter.shutdown()
            if envs is not None:
                envs.close()
            self._tell("on_run_end")
            self._record_notes()  # what the observers said while ending
        return RunResult(status, self.epoch, self.files.run_dir, reason)

    def _apply_control(self) -> None:
        self._record_notes()
        new = self.control.take_settings(self.settings)
        if new is None:
            return
        changes = [
            f"{field.name} {getattr(self.settings, field.name)} -> {getattr(new, field.name)}"
            for field in dataclasses.fields(Settings)
            if getattr(self.settings, field.name) != getattr(new, field.name)
        ]
        self.settings = new
        set_learning_rate(self.policy_optimizer, new.pi_lr)
        self._event("control", "applied from this epoch: " + ", ".join(changes))

    def _run_epoch(
        self,
        envs: VectorEnv,
        observations: np.ndarray,
        tracker: EpisodeTracker,
        started: float,
        value_fitter: concurrent.futures.Executor,
    ) -> np.ndarray:
        config = self.config
        epoch_started = time.perf_counter()
        # Line 3-4: pi_old <- pi, and collect the roll-out with it.
        rng = np.random.default_rng([config.seed, self.epoch, 1])
        if config.robot_every and self.epoch % config.robot_every == 0:
            envs.record_states(config.robot_frames)  # for the robot clips: cheap, and off the render path
        rollout = collect_rollout(envs, self.policy, observations, tracker, config.steps_per_env, rng)
        rollout_done = time.perf_counter()
        self.env_steps += rollout.rewards.size
        batch = prepare_batch(
            rollout, self.value, epoch=self.epoch, gamma=config.gamma, gae_lambda=config.gae_lambda
        )

        # Line 15's value fit needs the batch only, not what lines 7-13 make of the policy, so
        # it runs beside them in a thread of its own: torch lets go of the GIL in its kernels,
        # so on two cores the update takes about as long as the longer of the two. Each op
        # runs whole in the thread that calls it (one intra-op thread), so every number is
        # the one the two would give done in turn (tests/test_reproducibility.py). One thread
        # for the whole run: a new one each epoch grows the trainer's memory (bench/soak.py).
        value_fit = value_fitter.submit(
            timed_value_fit, self.value, self.value_optimizer, batch, config.value_iterations, self.epoch
        )
        try:
            update = self._policy_iterations(batch)
        except BaseException:
            concurrent.futures.wait([value_fit])  # no epoch goes on, or ends, under a running fit
            raise
        policy_secs = time.perf_counter() - rollout_done
        value_fit.result()
        update_done = time.perf_counter()

        self.epoch += 1
        self.episodes_started = tracker.episodes_started.copy()
        self.env_position = EnvPosition(envs.replays(), tracker.returns.copy(), tracker.lengths.copy())
        record = epoch_record(
            self.epoch - 1, self.env_steps, self.update - 1, rollout, batch, update,
            value_fit.result(), self.policy, algorithm(config.algo).clip_rule,
            times=(epoch_started, rollout_done, policy_secs, update_done, started),
        )  # fmt: skip
        self.files.append_epoch(record)
        numbered = self.epoch % config.checkpoint_every == 0 or self.epoch == self.total_epochs
        path = self.files.save_checkpoint(
            checkpoint_state(config, self.progress, self.learners, self.settings),
            epoch=self.epoch,
            keep_numbered=numbered,
        )
        if numbered:
            self._event(
                "checkpoint",
                f"saved {path.parent.name}/epoch_{self.epoch:05d}.pt after epoch {self.epoch - 1}",
                epoch=self.epoch - 1,
            )
        self._tell("on_epoch", record)
        return rollout.last_observations

    def _policy_iterations(self, batch: TrainingBatch) -> PolicyUpdate:
        """Lines 7-13, with a record to every observer per snapshot and the pause boundary between."""
        settings = self.settings

        def emit(snapshot: Snapshot) -> None:
            record = IterationRecord(
                update=self.update,
                epoch=self.epoch,
                iteration=snapshot.iteration,
                env_steps=self.env_steps,
                batch=batch.plane,
                log_ratio=as_numpy(snapshot.log_ratio),
                stats=snapshot.stats,
                early_stop=snapshot.early_stop,
                final=snapshot.final,
                settings=settings,
            )
            self.update += 1
            self._tell("on_iteration", record)
            if snapshot.early_stop:
                message = (
                    f"k1 KL {snapshot.stats.kl_k1:.4f} > target {settings.target_kl} at iteration {snapshot.iteration}"
                )
                self._event("early_stop", message, snapshot.iteration)

        if self.config.batch_schedule.keeps(self.epoch):
            state = kept_epoch_state(
                self.config,
                batch,
                self.learners,
                settings,
                epoch=self.epoch,
                obs_dim=self.obs_dim,
                act_dim=self.act_dim,
            )
            self.files.save_batch(self.epoch, state)
        return policy_iterations(
            self.policy,
            self.policy_optimizer,
            batch.policy,
            algo=algorithm(self.config.algo),
            settings=settings,
            on_snapshot=emit,
            between_iterations=lambda: self.control.wait_at("iteration"),
        )


def build_optimizers(
    config: TrainConfig, policy: torch.nn.Module, value: torch.nn.Module
) -> concurrent.futures.Future[tuple[torch.optim.Adam, torch.optim.Adam]]:
    """The policy's and the value function's Adam, built on a thread of their own.

    Why: a process's first stock optimizer imports ``torch._dynamo`` (each ``step`` needs it),
    over a second of the run's start-up (docs/benchmarks.md), and in Algorithm 1 nothing
    uses an optimizer before the first roll-out has ended: the roll-out acts with the policy
    alone. So the import overlaps the env workers' start and the first roll-out. Building an
    optimizer draws no random numbers and runs no kernel, so the run is the same either way;
    :attr:`Trainer.policy_optimizer` and :attr:`Trainer.value_optimizer` wait for it.
    """
    def build() -> tuple[torch.optim.Adam, torch.optim.Adam]:
        return adam(policy.parameters(), lr=config.pi_lr), adam(value.parameters(), lr=config.vf_lr)

    builder = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="optimizers")
    try:
        return builder.submit(build)
    finally:
        builder.shutdown(wait=False)
