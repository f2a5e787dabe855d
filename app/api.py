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

import atexit
import contextlib
import dataclasses
import json
import math
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.distributions import Categorical, Distribution, Independent, Normal, kl_divergence

from ppg_core.diagnostics import PlaneStatistics, snapshot_statistics
from ppg_core.plane import NO_CLIP, PPG_CLIP, PPO_CLIP, ClipRule
from ppg_core.records import EpochBatch, EpochRecord, EventRecord, IterationRecord, RunInfo, frozen_array
from ppg_core.settings import KeepSchedule, Settings

Points = Literal["loss", "rollout"]
Every = Literal["epoch", "step"]
Evaluate = Callable[[], tuple[torch.Tensor, Distribution | None]]
"""``() -> (log_prob [N], distribution or None)``: pi_theta on the whole roll-out, now."""

HEALTH_TOLERANCE = 1e-4
"""Largest |d| at a roll-out's first step (theta = theta_old) that float rounding explains;
past it something in the policy differs between acting and the loss (dropout, batch norm,
a stochastic layer), and the view says so."""

_RULES = {"ppo": PPO_CLIP, "ppg": PPG_CLIP, "none": NO_CLIP}


class PlaneLogError(ValueError):
    """Bad input to the plane logger; the message is one line naming the problem and the fix."""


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


# ---- per-sample quantities of a distribution ------------------------------------------------


def per_sample(values: torch.Tensor, count: int) -> torch.Tensor:
    """``[N]`` from ``[N]`` or ``[N, ...]`` (a Normal's per-dimension values summed, as its
    joint log-density sums them)."""
    return values.reshape(count, -1).sum(dim=1) if values.dim() > 1 else values


def parameters_of(distribution: Distribution) -> dict[str, torch.Tensor]:
    """The tensors that define a Normal, an Independent Normal or a Categorical, each with the
    batch as its first dimension (see :func:`rebuilt`)."""
    if isinstance(distribution, Normal):
        return {"loc": distribution.loc, "scale": distribution.scale}
    if isinstance(distribution, Categorical):
        return {"logits": distribution.logits}
    if isinstance(distribution, Independent):
        return parameters_of(distribution.base_dist)
    raise PlaneLogError(
        f"exact KL needs a Normal or Categorical distribution, got {type(distribution).__name__}: "
        "pass distribution_old=None for the estimators only"
    )


def rebuilt(like: Distribution, parameters: dict[str, torch.Tensor]) -> Distribution:
    """A distribution of ``like``'s kind with other :func:`parameters_of` (another batch of samples)."""
    if isinstance(like, Normal):
        return Normal(parameters["loc"], parameters["scale"], validate_args=False)
    if isinstance(like, Categorical):
        return Categorical(logits=parameters["logits"], validate_args=False)
    if isinstance(like, Independent):
        return Independent(rebuilt(like.base_dist, parameters), like.reinterpreted_batch_ndims, validate_args=False)
    raise PlaneLogError(f"exact KL needs a Normal or Categorical distribution, got {type(like).__name__}")


def take(distribution: Distribution, indices: torch.Tensor | np.ndarray) -> Distribution:
    """The distribution of the samples ``indices`` (a batch of a Normal, an Independent Normal or a Categorical)."""
    return rebuilt(distribution, {name: value[indices] for name, value in parameters_of(distribution).items()})


@torch.no_grad()
def exact_kl_and_entropy(
    new: Distribution, old: Distribution, count: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per sample: KL(new || old) (the paper's direction), KL(old || new), and the entropy per
    action dimension of ``new``, all float64 ``[N]``."""
    forward = per_sample(kl_divergence(new, old).double(), count)
    reverse = per_sample(kl_divergence(old, new).double(), count)
    entropy = new.entropy().double()
    entropy = entropy.reshape(count, -1).mean(dim=1) if entropy.dim() > 1 else entropy
    return forward, reverse, entropy


def ratio_band_count(log_ratio: torch.Tensor, clip_range: float) -> int:
    """Samples outside PPO's band ``|r - 1| > eps``, with r = exp(d) in float32 exactly as SB3's
    ``clip_fraction`` and CleanRL's ``clipfracs`` compute it: whatever the sign of A, so it
    also counts Q2 and Q4 points that PPO's min() does not clip."""
    return int((torch.abs(torch.exp(log_ratio.float()) - 1) > clip_range).sum())


def ppo_terms(advantages: torch.Tensor, log_ratio: torch.Tensor, clip_range: float) -> torch.Tensor:
    """PPO's per-sample clipped surrogate ``min(r A, clip(r, 1 - eps, 1 + eps) A)``."""
    ratio = torch.exp(log_ratio.double())
    advantages = advantages.double()
    return torch.minimum(ratio * advantages, torch.clamp(ratio, 1 - clip_range, 1 + clip_range) * advantages)


def check_finite(name: str, values: torch.Tensor) -> None:
    # In numpy: a minibatch's check is a microsecond there, tens in torch's op dispatch.
    bad = ~np.isfinite(values.detach().numpy())
    if bool(bad.any()):
        raise PlaneLogError(
            f"{name} holds {int(bad.sum())} NaN or infinite value(s) of {values.numel()}: "
            "the plane records finite numbers only (check the loss and the roll-out)"
        )


def as_vector(name: str, values: Any, count: int | None = None, *, grad_ok: bool = False) -> torch.Tensor:
    """A detached float32 ``[N]`` CPU copy, with the problems a caller can make said in one line."""
    if isinstance(values, torch.Tensor):
        if values.requires_grad and not grad_ok:
            raise PlaneLogError(
                f"{name} still requires grad: pi_old's values are constants; pass {name}.detach() "
                "(or compute it under torch.no_grad())"
            )
        tensor = values.detach().to("cpu")
    else:
        tensor = torch.as_tensor(np.asarray(values))
    tensor = tensor.reshape(-1) if tensor.dim() > 1 and tensor.shape[-1] == 1 else tensor
    if tensor.dim() != 1:
        raise PlaneLogError(f"{name} must be one value per sample, got shape {tuple(tensor.shape)}")
    if count is not None and tensor.shape[0] != count:
        raise PlaneLogError(f"{name} has {tensor.shape[0]} values, expected {count} (one per sample of this call)")
    tensor = tensor.to(torch.float32)
    check_finite(name, tensor)
    return tensor


# ---- the logger -----------------------------------------------------------------------------


@dataclass
class _Rollout:
    """One roll-out as the plane needs it."""

    epoch: int
    advantages: torch.Tensor
    """``[N]`` float32, normalised over the whole roll-out (the rollout meaning's x)."""
    log_prob_old: torch.Tensor
    distribution_old: Distribution | None
    evaluate: Evaluate | None
    env_index: np.ndarray
    step_index: np.ndarray
    episode_index: np.ndarray
    env_steps: int
    steps: int = 0
    """Gradient steps so far."""
    passes: int = 0
    """Passes completed."""
    snapshots: int = 0
    max_abs_d_first_step: float = math.nan
    outside_band: int = 0
    """Samples outside PPO's ratio band over every step of this roll-out (SB3's clip fraction x samples)."""
    stepped_samples: int = 0
    episode_returns: list[float] = field(default_factory=list)
    """Episodes that ended while this roll-out was collected."""
    episode_lengths: list[float] = field(default_factory=list)
    seen: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    pass_advantages: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pass_log_ratio: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pass_distribution: dict[str, torch.Tensor] | None = None
    """The parameters of pi_theta as each sample's step saw it, this pass (:func:`parameters_of`):
    the exact KL and the entropy are computed once per snapshot from them, not at every step."""
    pass_has_distribution: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def count(self) -> int:
        return int(self.advantages.shape[0])

    def start_pass(self) -> None:
        count = self.count
        self.seen = np.zeros(count, bool)
        self.pass_advantages = np.zeros(count, np.float32)
        self.pass_log_ratio = np.zeros(count, np.float32)
        self.pass_has_distribution = np.zeros(count, bool)

    def keep_distribution(self, distribution: Distribution, index: torch.Tensor, picked: np.ndarray) -> None:
        """Keep the parameters of the step's pi_theta for its samples ``index``."""
        kept = self.pass_distribution = self.pass_distribution or {}
        with torch.no_grad():
            for name, value in parameters_of(distribution).items():
                if value.dim() == 0 or value.shape[0] != index.shape[0]:
                    raise PlaneLogError(
                        f"distribution's {name} has shape {tuple(value.shape)}: give pi_theta on the "
                        f"minibatch's {index.shape[0]} states (batch first)"
                    )
                buffer = kept.get(name)
                if buffer is None or buffer.shape[1:] != value.shape[1:] or buffer.dtype != value.dtype:
                    buffer = kept[name] = torch.zeros((self.count, *value.shape[1:]), dtype=value.dtype)
                buffer[index] = value.detach().to("cpu")
        self.pass_has_distribution[picked] = True

    def pass_kl_and_entropy(self, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per chosen sample: KL(new || old), KL(old || new) and the entropy of pi_theta as its
        step saw it (NaN where a step gave no distribution)."""
        nan = np.full(chosen.shape[0], math.nan)
        if (
            self.distribution_old is None
            or self.pass_distribution is None
            or chosen.size == 0
            or not self.pass_has_distribution[chosen].all()
        ):
            return nan, nan, nan
        index = torch.from_numpy(chosen)
        new = rebuilt(self.distribution_old, {name: value[index] for name, value in self.pass_distribution.items()})
        forward, reverse, entropy = exact_kl_and_entropy(new, take(self.distribution_old, index), chosen.shape[0])
        return forward.numpy(), reverse.numpy(), entropy.numpy()


class PlaneLogger:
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
        if points not in ("loss", "rollout"):
            raise PlaneLogError(f"points must be 'loss' or 'rollout', got {points!r}")
        if every not in ("epoch", "step"):
            raise PlaneLogError(f"every must be 'epoch' or 'step', got {every!r}")
        if rule not in _RULES:
            raise PlaneLogError(f"rule must be one of {sorted(_RULES)}, got {rule!r}")
        if not (isinstance(clip_range, int | float) and 0 < clip_range < 1):
            raise PlaneLogError(f"clip_range must be in (0, 1), got {clip_range!r}")
        if target_kl is not None and not (math.isfinite(target_kl) and target_kl > 0):
            raise PlaneLogError(f"target_kl must be positive or None, got {target_kl!r}")
        self.run_dir = Path(out)
        if self.run_dir.exists():
            raise PlaneLogError(f"{self.run_dir} exists: give a new folder (a run is never overwritten)")
        self.source = Source(library=source) if isinstance(source, str) else source
        self.points, self.every = points, every
        self.rule: ClipRule = _RULES[rule]
        self.reference_rule: ClipRule = PPG_CLIP if self.rule is not PPG_CLIP else PPO_CLIP
        self.clip_range = float(clip_range)
        self.settings = Settings(upper=upper, lower=lower, clip_ratio=self.clip_range, target_kl=target_kl)
        self.env_id = env_id
        self.closed = False
        self.stopped_because: str | None = None
        """Set when bad input stopped the recording (the training goes on)."""
        self._rollout: _Rollout | None = None
        self._epoch = -1
        self._update = 0
        self._env_steps = 0
        self._episode_returns: list[float] = []
        self._episode_lengths: list[float] = []
        self._started = time.monotonic()
        self._lock = threading.Lock()
        self._pending_rollout_snapshot = False
        """points="rollout": a snapshot is due once the optimizer has stepped (taken at the next call)."""
        self._extras: dict[int, dict[str, float]] = {}
        """The scalars a library's run adds, by snapshot (``update``), until the recorder sends them."""

        from .rerun.live import quiet_rerun_logs

        quiet_rerun_logs()
        from .rerun.recorder import PlaneBudget, RerunRecorder

        self.run_dir.mkdir(parents=True)
        self.config: dict[str, Any] = {
            "source": self.source.library,
            "source_version": self.source.version,
            "iteration": self.source.iteration,
            "advantage_normalisation": self.source.advantage_normalisation,
            "points": points,
            "every": every,
            "points_meaning": (
                "as the loss saw them: each minibatch at its own theta, one pass assembles the cloud"
                if points == "loss"
                else "the whole roll-out re-evaluated under no_grad at the current theta"
            ),
            "rule": self.rule.name,
            "clip_range": self.clip_range,
            "target_kl": target_kl,
            "ppg_upper": upper,
            "ppg_lower": lower,
            "env": env_id,
            "seed": seed,
            **(config or {}),
        }
        (self.run_dir / "config.json").write_text(json.dumps(self.config, indent=2, default=str) + "\n")
        self._progress = (self.run_dir / "progress.csv").open("w", encoding="utf-8")
        self._progress.write(
            "epoch,env_steps,episodes,return_mean,return_min,return_max,gradient_steps,passes,"
            "clip_fraction_outside_band,max_abs_d_first_step\n"
        )
        self.viewer = None
        self.live = None
        if serve:
            from .rerun.live import LiveView
            from .rerun.viewer import RerunWebViewer
            from .serving import announce

            self.viewer = RerunWebViewer.start(host="127.0.0.1")
            self.live = LiveView(self.viewer, self.run_dir / "run.rrd")
            announce("ppg-viz: the plane, live", self.viewer.url, open_browser=open_browser)
        budget = PlaneBudget(plane_epochs) if plane_epochs is not None else PlaneBudget()
        self.recorder = RerunRecorder(
            self.run_dir / "run.rrd", live=self.live, budget=budget, extra_scalars=self._extra_scalars,
            library_run=True,
        )
        versions = {"torch": torch.__version__, "numpy": np.__version__, "ppg-viz": _version()}
        if self.source.version:
            versions[self.source.library] = self.source.version
        self.recorder.on_run_start(
            RunInfo(
                config=self.config,
                algo=self.rule.name if self.rule is not NO_CLIP else "vpg",  # type: ignore[arg-type]
                env_id=env_id,
                obs_dim=0,
                act_dim=0,
                total_epochs=0,
                start_epoch=0,
                run_dir=str(self.run_dir),
                versions=versions,
                settings=self.settings,
            )
        )
        _OPEN.add(self)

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
            returns, lengths = self._episode_returns, self._episode_lengths
            self._episode_returns, self._episode_lengths = [], []
            returns += [float(value) for value in episode_returns or ()]
            lengths += [float(value) for value in episode_lengths or ()]
            self._finish_rollout()
            if clip_range is not None and float(clip_range) != self.clip_range:
                if not 0 < float(clip_range) < 1:
                    raise PlaneLogError(f"clip_range must be in (0, 1), got {clip_range!r}")
                self.clip_range = float(clip_range)
                self.settings = dataclasses.replace(self.settings, clip_ratio=self.clip_range)
            adv = as_vector("advantages", advantages)
            count = int(adv.shape[0])
            old = as_vector("log_prob_old", log_prob_old, count).clone()  # the loop may reuse its buffer
            if self.points == "rollout" and evaluate is None:
                raise PlaneLogError(
                    "points='rollout' re-evaluates the whole roll-out: pass evaluate=... to rollout() "
                    "(or use points='loss')"
                )
            if distribution_old is not None:
                with torch.no_grad():
                    probe = per_sample(distribution_old.entropy(), count)  # checks the batch shape
                check_finite("distribution_old's entropy", probe)
            normalised = (adv - adv.mean()) / (adv.std() + 1e-8) if count > 1 else adv
            self._epoch += 1
            self._env_steps = int(env_steps) if env_steps is not None else self._env_steps + count
            rollout = _Rollout(
                epoch=self._epoch,
                advantages=normalised,
                log_prob_old=old,
                distribution_old=distribution_old,
                evaluate=evaluate,
                env_index=self._facts("env_index", env_index, count, np.zeros(count, np.int32)),
                step_index=self._facts("step_index", step_index, count, np.arange(count, dtype=np.int32)),
                episode_index=self._facts("episode_index", episode_index, count, np.zeros(count, np.int64)),
                env_steps=self._env_steps,
            )
            rollout.start_pass()
            rollout.episode_returns, rollout.episode_lengths = returns, lengths
            self._rollout = rollout
            if self.points == "rollout":
                self._snapshot_rollout(first=True)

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
            self._take_pending_snapshot()
            rollout = self._rollout
            if rollout is None:
                raise PlaneLogError("step() before rollout(): tell the roll-out first (after computing the advantages)")
            picked = np.asarray(indices.detach().cpu() if isinstance(indices, torch.Tensor) else indices)
            picked = picked.reshape(-1).astype(np.int64, copy=False)
            size = int(picked.shape[0])
            if size == 0 or int(picked.min()) < 0 or int(picked.max()) >= rollout.count:
                raise PlaneLogError(
                    f"indices must pick samples 0..{rollout.count - 1} of this roll-out, got "
                    f"{'none' if size == 0 else f'{int(picked.min())}..{int(picked.max())}'} (the roll-out told to rollout() has {rollout.count})"
                )
            index = torch.from_numpy(picked)
            adv = as_vector("advantages", advantages, size)
            new = as_vector("log_prob", log_prob, size, grad_ok=True)
            d = new - rollout.log_prob_old[index]  # the loss's own subtraction, in float32
            if rollout.seen[picked].any():  # a sample comes again: the previous pass is over
                self._end_pass()
            if rollout.steps == 0:
                rollout.max_abs_d_first_step = float(d.abs().max())
                if rollout.max_abs_d_first_step > HEALTH_TOLERANCE:
                    self._note(
                        "health",
                        f"first step of roll-out {rollout.epoch}: |d| up to {rollout.max_abs_d_first_step:.3g} where "
                        "theta = theta_old (float rounding gives < 1e-6): the policy acts differently than the "
                        "loss evaluates it (dropout, batch norm or a stochastic layer?)",
                    )
            rollout.outside_band += ratio_band_count(d, self.clip_range)
            rollout.stepped_samples += size
            if self.points == "loss":
                rollout.seen[picked] = True
                rollout.pass_advantages[picked] = adv.numpy()
                rollout.pass_log_ratio[picked] = d.numpy()
                if distribution is not None and rollout.distribution_old is not None:
                    rollout.keep_distribution(distribution, index, picked)
                if self.every == "step":
                    self._snapshot_loss(final=False, early_stop=early_stop)
                elif rollout.seen.all():
                    self._end_pass()
            else:
                rollout.seen[picked] = True
            if early_stop:
                self._note("early_stop", f"early stop before gradient step {rollout.steps} of roll-out {rollout.epoch}")
                return
            rollout.steps += 1
            if self.points == "rollout" and (self.every == "step" or rollout.seen.all()):
                self._pending_rollout_snapshot = True  # taken once the optimizer has stepped

    def after_step(self) -> None:
        """For ``points="rollout", every="step"``: re-evaluate now that the optimizer stepped
        (the SB3 callback calls it; a loop of your own calls it after ``optimizer.step()``)."""
        if not self.active:
            return
        with self._guard():
            self._take_pending_snapshot()

    def _take_pending_snapshot(self) -> None:
        if self._pending_rollout_snapshot and self._rollout is not None:
            self._pending_rollout_snapshot = False
            self._snapshot_rollout()
            if self._rollout.seen.all():  # that step ended a pass
                self._rollout.passes += 1
                self._rollout.start_pass()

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
        _OPEN.discard(self)
        self.recorder.on_run_end()
        self._progress.close()
        if self.viewer is not None:
            self.viewer.stop()

    def __enter__(self) -> PlaneLogger:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ---- snapshots ----------------------------------------------------------------------------

    def _end_pass(self) -> None:
        """The loss mode's pass is over: its assembled cloud is a snapshot (every="epoch")."""
        rollout = self._rollout
        assert rollout is not None
        if rollout.seen.any():
            if self.points == "loss" and self.every == "epoch":
                self._snapshot_loss(final=False)
            rollout.passes += 1
        rollout.start_pass()

    def _finish_rollout(self) -> None:
        self._take_pending_snapshot()
        rollout = self._rollout
        if rollout is None:
            return
        if rollout.seen.any() and self.points == "loss":  # a pass cut short (an early stop)
            self._end_pass()
        self._rollout = None
        returns = np.asarray(rollout.episode_returns, np.float64)
        lengths = np.asarray(rollout.episode_lengths, np.float64)
        band = rollout.outside_band / rollout.stepped_samples if rollout.stepped_samples else math.nan
        record = EpochRecord(
            epoch=rollout.epoch,
            env_steps=rollout.env_steps,
            last_update=self._update - 1,
            episode_returns=frozen_array(returns),
            episode_lengths=frozen_array(lengths),
            stop_iteration=rollout.steps,
            early_stopped=False,
            value_loss_before=math.nan,
            value_loss_after=math.nan,
            value_steps=0,
            explained_variance=math.nan,
            policy_std=math.nan,
            entropy=math.nan,
            kl_k1=math.nan,
            kl_exact=math.nan,
            clip_fraction=band,
            objective_before=math.nan,
            objective_after=math.nan,
            steps_per_second=math.nan,
            epoch_secs=math.nan,
            wall_secs=time.monotonic() - self._started,
            rollout_secs=math.nan,
            update_secs=math.nan,
            policy_secs=math.nan,
            value_secs=math.nan,
            policy_state={},
        )
        self.recorder.on_epoch(record)

        def fmt(value: float) -> str:
            return "" if not math.isfinite(value) else repr(float(value))

        row = [
            str(rollout.epoch),
            str(rollout.env_steps),
            str(returns.size),
            fmt(returns.mean()) if returns.size else "",
            fmt(returns.min()) if returns.size else "",
            fmt(returns.max()) if returns.size else "",
            str(rollout.steps),
            str(rollout.passes),
            fmt(band),
            fmt(rollout.max_abs_d_first_step),
        ]
        self._progress.write(",".join(row) + "\n")
        self._progress.flush()

    def _snapshot_loss(self, *, final: bool, early_stop: bool = False) -> None:
        rollout = self._rollout
        assert rollout is not None
        chosen = np.flatnonzero(rollout.seen)
        statistics = self._statistics(
            torch.from_numpy(rollout.pass_advantages[chosen]),
            torch.from_numpy(rollout.pass_log_ratio[chosen]),
            *rollout.pass_kl_and_entropy(chosen),
        )
        self._emit(rollout, chosen, rollout.pass_advantages[chosen], rollout.pass_log_ratio[chosen], statistics,
                   final=final, early_stop=early_stop)

    @torch.no_grad()
    def _snapshot_rollout(self, *, first: bool = False) -> None:
        rollout = self._rollout
        assert rollout is not None and rollout.evaluate is not None
        with torch.random.fork_rng(devices=[]):  # the loop's random streams stay as they were
            log_prob, distribution = rollout.evaluate()
        count = rollout.count
        d = as_vector("evaluate()'s log_prob", log_prob, count, grad_ok=True) - rollout.log_prob_old
        if first:
            rollout.max_abs_d_first_step = float(d.abs().max())
        nan = np.full(count, math.nan)
        forward, reverse, entropy = nan, nan, nan
        if distribution is not None and rollout.distribution_old is not None:
            kl = exact_kl_and_entropy(distribution, rollout.distribution_old, count)
            forward, reverse, entropy = (values.numpy() for values in kl)
        elif distribution is not None:
            entropy = exact_kl_and_entropy(distribution, distribution, count)[2].numpy()
        statistics = self._statistics(rollout.advantages, d, forward, reverse, entropy)
        chosen = np.arange(count)
        self._emit(rollout, chosen, rollout.advantages.numpy(), d.numpy(), statistics, final=False, early_stop=False)

    def _statistics(
        self, advantages: torch.Tensor, log_ratio: torch.Tensor, kl: np.ndarray, kl_reverse: np.ndarray, entropy: np.ndarray
    ) -> PlaneStatistics:
        return snapshot_statistics(
            advantages=advantages,
            log_ratio=log_ratio,
            terms=ppo_terms(advantages, log_ratio, self.clip_range),
            settings=self.settings,
            kl_exact=float(kl.mean()) if kl.size else math.nan,
            kl_exact_reverse=float(kl_reverse.mean()) if kl_reverse.size else math.nan,
            entropy=float(entropy.mean()) if entropy.size else math.nan,
        )

    def _emit(
        self,
        rollout: _Rollout,
        chosen: np.ndarray,
        advantages: np.ndarray,
        log_ratio: np.ndarray,
        statistics: PlaneStatistics,
        *,
        final: bool,
        early_stop: bool,
    ) -> None:
        batch = EpochBatch(
            epoch=rollout.epoch,
            advantages=frozen_array(advantages.astype(np.float32, copy=True)),
            env_index=frozen_array(rollout.env_index[chosen]),
            step_index=frozen_array(rollout.step_index[chosen]),
            episode_index=frozen_array(rollout.episode_index[chosen]),
        )
        record = IterationRecord(
            update=self._update,
            epoch=rollout.epoch,
            iteration=rollout.snapshots,
            env_steps=rollout.env_steps,
            batch=batch,
            log_ratio=frozen_array(log_ratio.astype(np.float32, copy=True)),
            stats=statistics,
            early_stop=early_stop,
            final=final,
            settings=self.settings,
            pass_index=rollout.passes,
            minibatch=rollout.steps,
        )
        self._update += 1
        rollout.snapshots += 1
        upper, lower = statistics.counts.clipped(self.reference_rule)
        self._extras[record.update] = {
            "counts/outside_band": float(ratio_band_count(torch.from_numpy(log_ratio), self.clip_range)),
            f"counts/reference/{self.reference_rule.name}_clip_upper": float(upper),
            f"counts/reference/{self.reference_rule.name}_clip_lower": float(lower),
            "health/max_abs_d_first_step": rollout.max_abs_d_first_step,
        }
        self.recorder.on_iteration(record)

    def _extra_scalars(self, record: IterationRecord) -> dict[str, float]:
        """The scalars a library's run adds to each snapshot (docs/recording.md, schema 3)."""
        return self._extras.pop(record.update, {})

    # ---- helpers ------------------------------------------------------------------------------

    def _note(self, kind: Any, message: str) -> None:
        rollout = self._rollout
        self.recorder.on_event(
            EventRecord(
                update=self._update, epoch=rollout.epoch if rollout else max(self._epoch, 0),
                iteration=rollout.snapshots if rollout else 0, kind=kind, message=message,
            )
        )

    @staticmethod
    def _facts(name: str, values: Any, count: int, default: np.ndarray) -> np.ndarray:
        if values is None:
            return default
        array = np.asarray(values).reshape(-1)
        if array.shape[0] != count:
            raise PlaneLogError(f"{name} has {array.shape[0]} values, expected {count} (one per roll-out sample)")
        return array.astype(default.dtype)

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
            except PlaneLogError as error:
                self.stopped_because = str(error)
                print(f"ppg-viz: recording stopped: {error}; training goes on, {self.run_dir} keeps what came before",
                      file=sys.stderr, flush=True)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ppg-viz")
    except PackageNotFoundError:
        return "unknown"


_OPEN: weakref.WeakSet[PlaneLogger] = weakref.WeakSet()


@atexit.register
def _close_open_loggers() -> None:
    for logger in list(_OPEN):
        with contextlib.suppress(Exception):
            logger.close()


__all__ = ["Every", "PlaneLogError", "PlaneLogger", "Points", "Source"]
