"""What the trainer tells its observers: immutable records, and the observer protocol.

A record is data, not behaviour: frozen dataclasses of read-only numpy arrays and plain
numbers, so the same record feeds the terminal, progress.csv, rerun, viser and the tests.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Mapping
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


SnapshotPoints = Literal["iteration", "loss", "rollout", "tokens"]
"""What a snapshot's points are (docs/recording.md, "What a run is"):

- ``iteration``: the whole roll-out at the theta of one of Algorithm 1's policy iterations
  (ppg-viz's own trainer, a full-batch step per iteration);
- ``loss``: each sample once, at the (A, d) its minibatch's loss used (one pass assembles the cloud);
- ``rollout``: the whole roll-out re-evaluated at the current theta, between a loop's minibatch steps;
- ``tokens``: each completion token an LLM trainer's loss saw in one micro-batch (TRL's GRPO), at
  the (A, d) the loss computed, classed under its own rule.
"""

SNAPSHOT_POINTS_MEANING: dict[SnapshotPoints, str] = {
    "iteration": "the whole roll-out at the theta of one policy iteration (Algorithm 1)",
    "loss": "as the loss saw them: each minibatch at its own theta, one pass assembles the cloud",
    "rollout": "the whole roll-out re-evaluated under no_grad at the current theta",
    "tokens": "each completion token one micro-batch's loss saw, at (A, d) as the loss computed them",
}


@dataclass(frozen=True)
class Producer:
    """What produced a run and what its snapshots mean: said once, at run start, by every producer.

    ppg-viz's own trainer, a library's loop told through :mod:`ppg_viz.api` (Stable-Baselines3,
    CleanRL, your own), and what comes next all fill this one record; a view reads from it
    whether snapshots have ``pass`` and ``minibatch`` timelines, which rule clips, and what to
    say of a cloud.
    """

    name: str
    """``ppg-viz`` (the trainer), ``stable-baselines3``, ``cleanrl``, or a loop's own name."""
    version: str
    clip_rule: str
    """The run's own rule by name (``ppg``, ``ppo``, ``none``: :data:`ppg_core.plane.CLIP_RULES`);
    its bounds are the :class:`Settings` in force (``RunInfo.settings``, then each snapshot's)."""
    points: SnapshotPoints
    iteration: str
    """What one step of the policy is, in words."""
    advantage_normalisation: str
    """How the advantages a snapshot's x shows were normalised, in words."""

    @property
    def minibatch_loop(self) -> bool:
        """Snapshots between minibatch steps, with ``pass`` and ``minibatch`` timelines (schema 3 on)."""
        return self.points != "iteration"

    @property
    def points_meaning(self) -> str:
        return SNAPSHOT_POINTS_MEANING[self.points]


@dataclass(frozen=True)
class RunInfo:
    """Once, when the run starts (or resumes)."""

    config: dict[str, Any]
    """The run's configuration as a dict (the trainer's TrainConfig; a library loop's own settings)."""
    producer: Producer
    env_id: str
    start_epoch: int
    """0 for a new run; the first epoch to run when resuming."""
    run_dir: str
    versions: dict[str, str]
    settings: Settings
    algo: AlgorithmName | None = None
    """The trainer's algorithm; None for a run the trainer did not produce (its rule is ``producer.clip_rule``)."""
    obs_dim: int | None = None
    """None where the producer does not say (a library's loop)."""
    act_dim: int | None = None
    total_epochs: int | None = None
    """None where the producer does not know in advance."""

    @property
    def title(self) -> str:
        """``ppg on HopperBulletEnv-v0``, ``ppo (cleanrl) on Pendulum-v1``."""
        what = self.algo if self.algo is not None else f"{self.producer.clip_rule} ({self.producer.name})"
        return f"{what} on {self.env_id}"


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
    facts: Mapping[str, np.ndarray] | None = None
    """``[N]`` per-point facts by name, shown when a point is selected, in place of the env,
    step and episode (a token's text, its position, its completion's reward and group); None:
    ``rollout_step``, ``env``, ``episode``."""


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
    class_ids: np.ndarray | None = None
    """``[N]`` :class:`ppg_core.plane.PointClass` ids under the producer's own rule, where its loss
    decides them (TRL's: A > 0 strictly for a high clip, delta's two-sided clip); None: the
    recorder classifies the points under the run's rule."""
    note: str = ""
    """What the plane says of this snapshot besides what it is (the on-policy case)."""
    producer_scalars: Mapping[str, float] | None = None
    """Scalars the producer adds to this snapshot, by entity path (a minibatch loop's
    ``counts/outside_band``, ``counts/reference/*``, ``health/*``: docs/recording.md)."""

    @property
    def advantages(self) -> np.ndarray:
        return self.batch.advantages


@dataclass(frozen=True)
class RolloutRecord:
    """Once per roll-out (an epoch), whoever produced the run: what every producer has."""

    epoch: int
    env_steps: int
    last_update: int
    """The update counter of the epoch's last snapshot."""
    episode_returns: np.ndarray
    """``[episodes]`` raw, unnormalised returns of the episodes that ended in this epoch."""
    episode_lengths: np.ndarray
    stop_iteration: int
    """Policy steps taken on this roll-out (the trainer's iterations, a loop's gradient steps)."""
    wall_secs: float
    """Since the run (or the resumed part) started."""

    @property
    def return_mean(self) -> float:
        return float(self.episode_returns.mean()) if self.episode_returns.size else float("nan")


@dataclass(frozen=True)
class EpochRecord(RolloutRecord):
    """ppg-viz's own trainer, once per epoch, after the value fit."""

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
    clipped_fraction: float
    """Fraction of samples the run's own rule clips at the end (progress.csv's ``ClipFrac``)."""
    objective_before: float
    objective_after: float
    steps_per_second: float
    epoch_secs: float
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


@dataclass(frozen=True)
class MinibatchRolloutRecord(RolloutRecord):
    """A minibatch loop's roll-out told through :mod:`ppg_viz.api` (SB3, CleanRL, your own)."""

    passes: int
    """Passes over the roll-out completed (the library's "epochs")."""
    outside_band_fraction: float
    """Of the samples of every step: ``|r - 1| > eps`` whatever the sign of A (SB3's
    ``clip_fraction``, CleanRL's ``clipfracs``); not the fraction the rule clips. NaN: no step."""
    max_abs_d_first_step: float
    """``max |d|`` at the roll-out's first step, where theta = theta_old (the health check)."""


@dataclass(frozen=True)
class TokenRolloutRecord(RolloutRecord):
    """An LLM trainer's generation batch told through :mod:`ppg_viz.trl`: its episodes are its
    completions (returns: their rewards, lengths: their tokens under the loss's mask)."""

    passes: int
    """Passes over the batch (TRL's ``num_iterations``) seen."""
    tokens: int
    """Points the loss saw over the batch's snapshots (tokens, or completions at sequence level)."""
    clipped_low_fraction: float
    """Of ``tokens``: clipped below (TRL's ``clip_ratio/low_mean``, over the whole batch)."""
    clipped_high_fraction: float
    """Of ``tokens``: clipped above (TRL's ``clip_ratio/high_mean``)."""
    on_policy: bool
    """pi_old was pi_theta for every snapshot: d = 0, the clip cannot act."""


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
    "on_policy",
    "rank_zero",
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

    def on_epoch(self, record: RolloutRecord) -> None:  # any producer's (the trainer's, TRL's)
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
