"""The advantage-policy plane of your own PyTorch policy-gradient loop (docs/integrations.md).

Tell a :class:`PlaneLogger` each roll-out (its advantages and pi_old's log-probabilities),
then each gradient step (which samples, the advantages the loss used, the new
log-probabilities), and it writes a run folder with ``run.rrd`` in the documented schema
(docs/recording.md), the same recording and views as ``ppg-viz train``::

    import ppg_viz

    plane = ppg_viz.PlaneLogger("runs/my-ppo", clip_range=0.2, source="cleanrl")
    ...
    plane.rollout(advantages=b_advantages, log_prob_old=b_logprobs)           # after GAE
    plane.step(indices=mb_inds, advantages=mb_advantages, log_prob=newlogprob)  # beside the loss

Two meanings of a snapshot, labelled in the recording (``run/config``, ``points``):

- ``points="loss"`` (default): the points exactly as the loss saw them. Each minibatch's
  samples sit at the theta of the step that used them, with the advantage that step used
  (SB3 and CleanRL normalise per minibatch); one pass over the roll-out assembles the whole
  cloud. It costs copies of what the loss computed anyway.
- ``points="rollout"``: the whole roll-out re-evaluated under ``torch.no_grad`` at the
  current theta (after every pass, or after every step with ``every="step"``), with the
  advantages normalised over the whole roll-out: the paper's meaning of a snapshot
  (Algorithm 1 evaluates the full batch at every iteration). It costs one forward pass over
  the roll-out per snapshot.

This module imports torch, numpy and rerun only: no simulator, no viser, no Ray.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.distributions import Distribution

from ppg_core.plane import CLIP_RULES
from ppg_core.records import EventKind, Producer, SnapshotPoints
from ppg_core.run_files import RunFolderError
from ppg_core.settings import KeepSchedule, Settings

from .plane_logger.at_exit import close_at_exit, closed
from .plane_logger.distributions import per_sample
from .plane_logger.inputs import (
    HEALTH_TOLERANCE,
    PlaneLogError,
    as_vector,
    check_finite,
    per_sample_facts,
    ratio_band_count,
)
from .plane_logger.rollout import Evaluate, Rollout

Points = Literal["loss", "rollout"]
Every = Literal["epoch", "step"]


@dataclass(frozen=True)
class Source:
    """What produced the run, recorded in ``run/config`` and ``config.json``."""

    library: str = "custom"
    """``stable-baselines3``, ``cleanrl``, or your own loop's name."""
    version: str = ""
    iteration: str = "one gradient step on one minibatch"
    """What one step (one ``step`` call) is."""
    advantage_normalisation: str = "per minibatch: (A - mean) / (std + 1e-8)"
    """How the advantages the loss used were normalised."""

    def producer(self, *, clip_rule: str, points: SnapshotPoints) -> Producer:
        """The run's :class:`ppg_core.records.Producer`: this source, under ``clip_rule``, with ``points``' snapshots."""
        return Producer(
            name=self.library,
            version=self.version,
            clip_rule=clip_rule,
            points=points,
            iteration=self.iteration,
            advantage_normalisation=self.advantage_normalisation,
        )


class StopsOnBadInput:
    """A recording that bad input, or a run folder that cannot be written (a full disk), stops
    with one line on stderr, while the user's training goes on (tests/test_api.py,
    tests/test_disk.py)."""

    run_dir: Path
    closed: bool = False
    stopped_because: str | None = None
    """Set when bad input stopped the recording (the training goes on)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:
        """Recording: not closed, and not stopped by bad input."""
        return not self.closed and self.stopped_because is None

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        """Bad input stops the recording with one line; the user's training goes on."""
        with self._lock:
            try:
                yield
            except (PlaneLogError, RunFolderError) as error:  # bad input, or a folder that cannot be written
                self.stopped_because = str(error)
                print(f"ppg-viz: recording stopped: {error}; training goes on, {self.run_dir} keeps what came before",
                      file=sys.stderr, flush=True)


class PlaneLogger(StopsOnBadInput):
    """Records the advantage-policy plane of a PPO-style loop into a run folder.

    Args:
        out: the run folder to create; it must not exist (a run is never overwritten).
        clip_range: PPO's eps (its lines d = log(1 + eps), log(1 - eps) are drawn and counted).
        rule: the loop's own clip rule: ``"ppo"`` (default), ``"ppg"`` or ``"none"``; the
            other of PPO/PPG is drawn faintly and counted under ``counts/reference``.
        target_kl: the loop's early-stop target, drawn beside the KL estimators (None: none).
        upper, lower: PPG's u_b and l_b for the faint comparison lines (the paper's 0.2, -0.2).
        points, every: which snapshots (see the module docstring).
        source: what produced the run (:class:`Source`; a string names the library).
        env_id, seed, config: recorded in ``run/config`` and ``config.json``.
        serve: also serve rerun's web viewer live (loopback) and print its address.
        plane_epochs: which roll-outs keep their point clouds in ``run.rrd`` (every scalar is kept).

    Everything told is kept: a logger never closed is closed at interpreter exit (the script's
    end, an exception, Ctrl-C), before rerun shuts its streams down (tests/test_api.py runs a
    script without ``close()``, and one interrupted mid-pass).
    """

    def __init__(
        self,
        out: str | Path,
        *,
        clip_range: float = 0.2,
        rule: Literal["ppo", "ppg", "none"] = "ppo",
        target_kl: float | None = None,
        upper: float = 0.2,
        lower: float = -0.2,
        points: Points = "loss",
        every: Every = "epoch",
        source: Source | str = "custom",
        env_id: str = "unknown",
        seed: int | None = None,
        config: dict[str, Any] | None = None,
        serve: bool = False,
        open_browser: bool = False,
        plane_epochs: KeepSchedule | None = None,
    ) -> None:
        check_arguments(points=points, every=every, rule=rule, clip_range=clip_range, target_kl=target_kl)
        self.run_dir = Path(out)
        if self.run_dir.exists():
            raise PlaneLogError(f"{self.run_dir} exists: give a new folder (a run is never overwritten)")
        self.source = Source(library=source) if isinstance(source, str) else source
        self.points, self.every = points, every
        self.clip_range = float(clip_range)
        super().__init__()
        self._rollout: Rollout | None = None
        self._epoch = -1
        self._env_steps = 0
        self._episode_returns: list[float] = []
        self._episode_lengths: list[float] = []

        from .rerun.live import quiet_rerun_logs

        quiet_rerun_logs()  # before rerun loads (it reads the filter once)
        from .plane_logger.run import LibraryRun
        from .plane_logger.snapshots import LossSnapshots, RolloutSnapshots, Snapshots

        producer = self.source.producer(clip_rule=rule, points=points)
        settings = Settings(upper=upper, lower=lower, clip_ratio=self.clip_range, target_kl=target_kl)
        run_config = {"every": every, "env": env_id, "seed": seed, **(config or {})}
        self.run = LibraryRun.start(
            self.run_dir, producer=producer, settings=settings, config=run_config, env_id=env_id,
            serve=serve, open_browser=open_browser, plane_epochs=plane_epochs,
        )  # fmt: skip
        self.config = self.run.config
        self.viewer = self.run.viewer
        self.snapshots: Snapshots = (LossSnapshots if points == "loss" else RolloutSnapshots)(self.run, every)
        close_at_exit(self)

    @property
    def settings(self) -> Settings:
        return self.run.settings

    # ---- what the loop tells ------------------------------------------------------------------

    def rollout(
        self,
        *,
        advantages: Any,
        log_prob_old: Any,
        distribution_old: Distribution | None = None,
        evaluate: Evaluate | None = None,
        env_steps: int | None = None,
        env_index: Sequence[int] | np.ndarray | None = None,
        step_index: Sequence[int] | np.ndarray | None = None,
        episode_index: Sequence[int] | np.ndarray | None = None,
        episode_returns: Sequence[float] | None = None,
        episode_lengths: Sequence[float] | None = None,
        clip_range: float | None = None,
    ) -> None:
        """A new roll-out, before its first gradient step.

        Args:
            advantages: ``[N]`` the roll-out's advantages (raw or normalised; the rollout
                meaning normalises them over the roll-out itself).
            log_prob_old: ``[N]`` pi_old's log-probabilities of the taken actions, as the loss
                subtracts them (CleanRL's ``b_logprobs``, SB3's ``old_log_prob``).
            distribution_old: pi_old on the roll-out's states (batch ``[N]`` or ``[N, act_dim]``):
                gives the exact KL and the entropy; without it they are NaN.
            evaluate: ``() -> (log_prob [N], distribution)`` of the current policy on the whole
                roll-out; needed by ``points="rollout"``, called under ``torch.no_grad``. It
                may be called as late as the next ``rollout()`` (the snapshot after a step is
                taken once the optimizer has stepped), so it must hold on to this roll-out's
                observations and actions, not read a buffer the loop refills.
            env_steps: environment steps so far (default: the samples seen so far).
            env_index, step_index, episode_index: per-sample facts shown when a point is selected.
            episode_returns, episode_lengths: episodes that ended during this roll-out (or
                tell them one by one with :meth:`episode`).
            clip_range: PPO's eps from this roll-out on, where a schedule changes it.
        """
        if not self.active:
            return
        with self._guard():
            # Episodes told since the last roll-out were collected for this one (with its pi_old).
            returns = [*self._episode_returns, *map(float, episode_returns or ())]
            lengths = [*self._episode_lengths, *map(float, episode_lengths or ())]
            self._episode_returns, self._episode_lengths = [], []
            self._finish_rollout()
            if clip_range is not None and float(clip_range) != self.clip_range:
                check_arguments(clip_range=clip_range)
                self.clip_range = float(clip_range)
                self.run.settings = dataclasses.replace(self.run.settings, clip_ratio=self.clip_range)
            adv, old = pi_old_values(advantages, log_prob_old, distribution_old)
            count = int(adv.shape[0])
            if self.points == "rollout" and evaluate is None:
                raise PlaneLogError(
                    "points='rollout' re-evaluates the whole roll-out: pass evaluate=... to rollout() "
                    "(or use points='loss')"
                )
            self._epoch += 1
            self._env_steps = int(env_steps) if env_steps is not None else self._env_steps + count
            rollout = Rollout(
                epoch=self._epoch,
                advantages=(adv - adv.mean()) / (adv.std() + 1e-8) if count > 1 else adv,  # over the roll-out
                log_prob_old=old,
                distribution_old=distribution_old,
                evaluate=evaluate,
                env_index=per_sample_facts("env_index", env_index, count, np.zeros(count, np.int32)),
                step_index=per_sample_facts("step_index", step_index, count, np.arange(count, dtype=np.int32)),
                episode_index=per_sample_facts("episode_index", episode_index, count, np.zeros(count, np.int64)),
                env_steps=self._env_steps,
                episode_returns=returns,
                episode_lengths=lengths,
            )
            rollout.start_pass()
            self._rollout = rollout
            self.snapshots.begin(rollout)

    def step(
        self,
        *,
        indices: Any,
        advantages: Any,
        log_prob: torch.Tensor,
        distribution: Distribution | None = None,
        early_stop: bool = False,
    ) -> None:
        """One gradient step, with what its loss used: call it beside the loss, before ``optimizer.step()``.

        Args:
            indices: ``[B]`` which roll-out samples the minibatch holds (CleanRL's ``mb_inds``).
            advantages: ``[B]`` the advantages the loss used (after its normalisation).
            log_prob: ``[B]`` pi_theta's log-probabilities the loss used (may require grad: it is copied).
            distribution: pi_theta on the minibatch's states, for the exact KL and the entropy.
            early_stop: the loop stops here without taking this step (SB3's k3 stop).
        """
        if not self.active:
            return
        with self._guard():
            rollout = self._rollout
            if rollout is None:
                raise PlaneLogError("step() before rollout(): tell the roll-out first (after computing the advantages)")
            self.snapshots.settle(rollout)
            picked, adv, d = rollout.minibatch(indices, advantages, log_prob)
            if rollout.seen[picked].any():  # a sample comes again: the previous pass is over
                self.snapshots.end_pass(rollout)
            if rollout.steps == 0:
                rollout.max_abs_d_first_step = float(d.abs().max())
                if rollout.max_abs_d_first_step > HEALTH_TOLERANCE:
                    self._note("health", health_message(rollout))
            rollout.outside_band += ratio_band_count(d, self.clip_range)
            rollout.stepped_samples += int(picked.shape[0])
            self.snapshots.told(rollout, picked, adv, d, distribution, early_stop=early_stop)
            if early_stop:
                self._note("early_stop", f"early stop before gradient step {rollout.steps} of roll-out {rollout.epoch}")
                return
            rollout.steps += 1
            self.snapshots.stepped(rollout)

    def after_step(self) -> None:
        """For ``points="rollout", every="step"``: re-evaluate now that the optimizer stepped
        (the SB3 callback calls it; a loop of your own calls it after ``optimizer.step()``)."""
        if not self.active:
            return
        with self._guard():
            if self._rollout is not None:
                self.snapshots.settle(self._rollout)

    @property
    def rollouts_told(self) -> int:
        """Roll-outs told so far."""
        return self._epoch + 1

    def episode(self, episode_return: float, length: float | None = None) -> None:
        """An episode that ended (CleanRL's ``info["episode"]["r"]``, ``["l"]``): it belongs to
        the roll-out told next, whose samples it was collected with."""
        if not self.active:
            return
        with self._guard():
            self._episode_returns.append(float(np.asarray(episode_return).reshape(-1)[0]))
            if length is not None:
                self._episode_lengths.append(float(np.asarray(length).reshape(-1)[0]))

    def close(self) -> None:
        """Finish the last roll-out and write the file out (also at interpreter exit)."""
        if self.closed:
            return
        with self._guard():
            self._finish_rollout()
        self.closed = True
        closed(self)
        self.run.close()

    def __enter__(self) -> PlaneLogger:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ---- helpers ------------------------------------------------------------------------------

    def _finish_rollout(self) -> None:
        rollout, self._rollout = self._rollout, None
        if rollout is not None:
            self.snapshots.finish(rollout)
            self.run.end_rollout(rollout)

    def _note(self, kind: EventKind, message: str) -> None:
        rollout = self._rollout
        self.run.event(
            kind, message, epoch=rollout.epoch if rollout else max(self._epoch, 0),
            iteration=rollout.snapshots if rollout else 0,
        )  # fmt: skip

def check_arguments(**arguments: Any) -> None:
    """The logger's settings, each said in one line when it cannot be used."""
    choices = {"points": ("loss", "rollout"), "every": ("epoch", "step"), "rule": tuple(sorted(CLIP_RULES))}
    for name, allowed in choices.items():
        if name in arguments and arguments[name] not in allowed:
            raise PlaneLogError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {arguments[name]!r}")
    clip_range = arguments.get("clip_range", 0.2)
    if not (isinstance(clip_range, int | float) and 0 < clip_range < 1):
        raise PlaneLogError(f"clip_range must be in (0, 1), got {clip_range!r}")
    target_kl = arguments.get("target_kl")
    if target_kl is not None and not (math.isfinite(target_kl) and target_kl > 0):
        raise PlaneLogError(f"target_kl must be positive or None, got {target_kl!r}")


def pi_old_values(advantages: Any, log_prob_old: Any, distribution_old: Distribution | None) -> tuple[torch.Tensor, torch.Tensor]:
    """A roll-out's ``[N]`` advantages and pi_old's log-probabilities (a copy: the loop may reuse
    its buffer), checked, with pi_old's distribution's batch shape."""
    adv = as_vector("advantages", advantages)
    count = int(adv.shape[0])
    old = as_vector("log_prob_old", log_prob_old, count).clone()
    if distribution_old is not None:
        with torch.no_grad():
            probe = per_sample(distribution_old.entropy(), count)  # checks the batch shape
        check_finite("distribution_old's entropy", probe)
    return adv, old


def health_message(rollout: Rollout) -> str:
    return (
        f"first step of roll-out {rollout.epoch}: |d| up to {rollout.max_abs_d_first_step:.3g} where "
        "theta = theta_old (float rounding gives < 1e-6): the policy acts differently than the "
        "loss evaluates it (dropout, batch norm or a stochastic layer?)"
    )


__all__ = ["Every", "PlaneLogError", "PlaneLogger", "Points", "Source"]
