"""What the trainer tells its observers: immutable records, and the observer protocol.

A record is data, not behaviour: frozen dataclasses of read-only numpy arrays and plain
numbers, so the same record feeds the terminal, progress.csv, rerun, viser and the tests.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from ppg_core.choices import AlgorithmName
from ppg_core.settings import Settings  # here too: the records carry it

if TYPE_CHECKING:  # the records load without torch: the run files read them at the CLI's edge
    from ppg_core.diagnostics import PlaneStatistics

logger = logging.getLogger(__name__)


def frozen_array(values: np.ndarray) -> np.ndarray:
    """A read-only view, so observers cannot change what others see."""
    array = np.asarray(values)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class RunInfo:
    """Once, when the run starts (or resumes)."""

    config: dict[str, Any]
    """The run's TrainConfig as a dict."""
    algo: AlgorithmName
    env_id: str
    obs_dim: int
    act_dim: int
    total_epochs: int
    start_epoch: int
    """0 for a new run; the first epoch to run when resuming."""
    run_dir: str
    versions: dict[str, str]
    settings: Settings


@dataclass(frozen=True)
class EpochBatch:
    """The roll-out of one epoch as the plane needs it; shared by all its iteration records."""

    epoch: int
    advantages: np.ndarray
    """``[N]`` float32, normalised (A-hat): the x of every plane point."""
    env_index: np.ndarray
    """``[N]`` int32, which env produced the sample."""
    step_index: np.ndarray
    """``[N]`` int32, the sample's step inside its env's roll-out of this epoch."""
    episode_index: np.ndarray
    """``[N]`` int64, a run-wide episode number (unique over envs)."""


@dataclass(frozen=True)
class IterationRecord:
    """One snapshot of the advantage-policy plane: before each policy step, and once after the last."""

    update: int
    """Run-wide snapshot counter, strictly increasing (the ``update`` timeline)."""
    epoch: int
    iteration: int
    """0 = before the first step (all d = 0); k = after k steps."""
    env_steps: int
    batch: EpochBatch
    log_ratio: np.ndarray
    """``[N]`` float32, d = log pi_theta(a|s) - log pi_old(a|s): the y of every plane point."""
    stats: PlaneStatistics
    """Counts, objective split, the KL estimators and the entropy of this snapshot."""
    early_stop: bool
    """The early stop fired here: no step follows this snapshot."""
    final: bool
    """The last snapshot of the epoch (after the last step)."""
    settings: Settings
    """The settings in force (bounds, target), so the snapshot can be classified alone."""
    pass_index: int | None = None
    """For a loop that steps on minibatches (Stable-Baselines3, CleanRL): the pass over the
    roll-out (their "epoch"); None for ppg-viz's own full-batch iterations."""
    minibatch: int | None = None
    """For such a loop: the gradient steps of this roll-out taken when the snapshot's last
    points were evaluated."""

    @property
    def advantages(self) -> np.ndarray:
        return self.batch.advantages


@dataclass(frozen=True)
class EpochRecord:
    """Once per epoch, after the value fit."""

    epoch: int
    env_steps: int
    last_update: int
    """The update counter of the epoch's last snapshot."""
    episode_returns: np.ndarray
    """``[episodes]`` raw, unnormalised returns of the episodes that ended in this epoch."""
    episode_lengths: np.ndarray
    stop_iteration: int
    """Policy steps taken this epoch (n if no early stop)."""
    early_stopped: bool
    value_loss_before: float
    value_loss_after: float
    value_steps: int
    """Value-function steps taken (always all of them)."""
    explained_variance: float
    policy_std: float
    """Mean over action dimensions of exp(log_std) after the update."""
    entropy: float
    kl_k1: float
    """At the end of the policy iterations."""
    kl_exact: float
    clip_fraction: float
    """Fraction of samples clipped under the run's own rule at the end."""
    objective_before: float
    objective_after: float
    steps_per_second: float
    epoch_secs: float
    wall_secs: float
    """Since the run (or the resumed part) started."""
    rollout_secs: float
    """Of ``epoch_secs``: collecting the roll-out with pi_old (Algorithm 1, line 4)."""
    update_secs: float
    """Of ``epoch_secs``, after the roll-out: advantages, then the policy iterations with
    their observers (lines 5-13) and the value fit (line 15) side by side."""
    policy_secs: float
    """Of ``update_secs``: advantages and the policy iterations."""
    value_secs: float
    """Of ``update_secs``: the value fit, in its own thread beside the policy iterations."""
    policy_state: dict[str, np.ndarray]
    """The policy's parameters after this epoch's update (read-only copies): what a robot
    renderer or an offline analysis needs to run the current policy."""
    simulator_states: np.ndarray | None = None
    """``[steps, state_size]`` env 0's simulator state after each of the epoch's first
    ``robot_frames`` steps, on the epochs that record them (:mod:`ppg_core.sim`);
    None on the others or for an env without a probe."""

    @property
    def return_mean(self) -> float:
        return float(self.episode_returns.mean()) if self.episode_returns.size else float("nan")


EventKind = Literal[
    "early_stop",
    "control",
    "nan_guard",
    "checkpoint",
    "dropped_frames",
    "resume",
    "resume_inexact",
    "paused",
    "stopped",
    "env_worker_died",
    "live_view_lost",
    "live_view_back",
    "robot_view_lost",
    "robot_clip_cut",
    "health",
]


@dataclass(frozen=True)
class EventRecord:
    """Something that happened: an early stop, a control change applied, a checkpoint..."""

    update: int
    epoch: int
    iteration: int
    kind: EventKind
    message: str


class Observer(Protocol):
    """What the trainer calls. Every method must return quickly: do I/O on your own thread
    (wrap yourself in :class:`QueuedObserver`)."""

    def on_run_start(self, info: RunInfo) -> None: ...
    def on_iteration(self, record: IterationRecord) -> None: ...
    def on_epoch(self, record: EpochRecord) -> None: ...
    def on_event(self, record: EventRecord) -> None: ...
    def on_run_end(self) -> None: ...


class BaseObserver:
    """Does nothing; subclass and override what you need."""

    def on_run_start(self, info: RunInfo) -> None:
        pass

    def on_iteration(self, record: IterationRecord) -> None:
        pass

    def on_epoch(self, record: EpochRecord) -> None:
        pass

    def on_event(self, record: EventRecord) -> None:
        pass

    def on_run_end(self) -> None:
        pass

    def on_idle(self) -> None:
        """Not the trainer's: :class:`QueuedObserver` calls it, on its thread, once the run has
        sent nothing for a while (paused, stepping, or between an epoch's end and its next
        snapshot), so that what the observer holds back can go out."""


_CLOSE = object()

IDLE_SECS = 2.0
"""Seconds without a record before :class:`QueuedObserver` calls its observer's ``on_idle``:
longer than the gaps within an update and between its last snapshot and the epoch's end."""


class QueuedObserver(BaseObserver):
    """Runs an observer on its own thread behind a bounded queue, so the trainer never waits.

    When the queue is full, plane snapshots (iteration records) are dropped, never epoch
    records or events; drops are counted and reported as a ``dropped_frames`` event to the
    wrapped observer itself, once the queue has room again. When no record came for
    ``idle_secs`` it calls the observer's ``on_idle`` once, until the next record arrives.
    """

    def __init__(self, inner: Observer, *, max_queued: int = 256, idle_secs: float = IDLE_SECS) -> None:
        self.inner = inner
        self.idle_secs = idle_secs
        """Quiet seconds before the observer's ``on_idle`` (if it has one) is called, once per quiet spell."""
        self.dropped = 0
        self._unreported_drops = 0
        self._failed_methods: set[str] = set()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_queued)
        self._thread = threading.Thread(target=self._drain, name=f"observer-{type(inner).__name__}", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        on_idle = getattr(self.inner, "on_idle", None)
        told_idle = True  # nothing to send before the first record
        while True:
            try:
                method, record = self._queue.get(timeout=None if told_idle or on_idle is None else self.idle_secs)
            except queue.Empty:
                method, record, told_idle = "on_idle", None, True
            else:
                told_idle = False
            if method is _CLOSE:
                return
            try:
                getattr(self.inner, method)(record) if record is not None else getattr(self.inner, method)()
            except Exception as error:  # a broken viewer must not stop training: one line, once per method
                if method not in self._failed_methods:
                    self._failed_methods.add(method)
                    logger.warning(
                        "observer %s failed in %s (%s: %s); training goes on without it there",
                        type(self.inner).__name__, method, type(error).__name__, error,
                    )  # fmt: skip

    def _put_always(self, method: str, record: Any) -> None:
        self._queue.put((method, record))  # blocks only if the viewer is far behind on scalars

    def on_run_start(self, info: RunInfo) -> None:
        self._put_always("on_run_start", info)

    def on_iteration(self, record: IterationRecord) -> None:
        try:
            if self._unreported_drops:
                self._queue.put_nowait(
                    (
                        "on_event",
                        EventRecord(
                            record.update,
                            record.epoch,
                            record.iteration,
                            "dropped_frames",
                            f"viewer fell behind: dropped {self._unreported_drops} plane snapshots",
                        ),
                    )
                )
                self._unreported_drops = 0
            self._queue.put_nowait(("on_iteration", record))
        except queue.Full:
            self.dropped += 1
            self._unreported_drops += 1

    def on_epoch(self, record: EpochRecord) -> None:
        self._put_always("on_epoch", record)

    def on_event(self, record: EventRecord) -> None:
        self._put_always("on_event", record)

    def on_run_end(self) -> None:
        """Wait for the observer to finish (a recorder closes and compacts its file here):
        30 s, then, saying so, up to 5 minutes more before giving up on it."""
        self._put_always("on_run_end", None)
        self._queue.put((_CLOSE, None))
        self._thread.join(timeout=30)
        if self._thread.is_alive():
            logger.warning("waiting for %s to finish (up to 5 more minutes)", type(self.inner).__name__)
            self._thread.join(timeout=300)
