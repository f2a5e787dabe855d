"""The hook on one TRL trainer: :class:`TrlWatch` wraps methods of the trainer instance, keeps each
generation batch's facts by row, and hands each ``_compute_loss`` call to the sink: as a
:class:`~.capture.LossCall` to a sink that finishes calls itself (``take_call``: the default
sink's recording process), as a finished :class:`~.snapshot.TokenSnapshot` to any other.

What the wrapped calls capture becomes a snapshot in :mod:`.capture`; this module keeps the
wrapping, the bookkeeping and the rule that the hook never stops training (bad input is one
line on stderr, :func:`say`, and the recording stops). :func:`~ppg_viz.trl.watch` checks the
trainer with :func:`_signature_problem` and builds the hook from :func:`_rule` and :func:`_facts`.
"""

from __future__ import annotations

import inspect
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, Final, Literal

import numpy as np
import torch

from ppg_core.settings import KeepSchedule

from .capture import (
    ROW_STRIDE,
    Generation,
    HostPoints,
    LossCall,
    LossTensors,
    PlaneWatchError,
    TokenTexts,
    finish,
    host_points,
    tokenizer_of,
)
from .rule import TrlClipRule
from .snapshot import ROW_KEY, Sink, TrlRunFacts

TESTED_TRL: Final = "1.20.0"
"""The TRL version whose ``_compute_loss`` this module mirrors (tests/test_trl.py)."""


def say(message: str) -> None:
    """One line on stderr, prefixed ``ppg-viz:``."""
    print("ppg-viz: " + " ".join(message.split()), file=sys.stderr, flush=True)


_METHODS: Final = (
    "_compute_loss",
    "_get_per_token_logps_and_entropies",
    "_generate_and_score_completions",
    "_calculate_rewards",
    "compute_loss",
)
_SIGNATURES: Final = {
    "_compute_loss": ("model", "inputs"),
    "_get_per_token_logps_and_entropies": ("model", "input_ids", "attention_mask", "logits_to_keep"),
    "_generate_and_score_completions": ("inputs",),
    "_calculate_rewards": ("inputs", "prompts", "completions", "completion_ids_list"),
}


class TrlWatch:
    """The hook on one trainer (:func:`~ppg_viz.trl.watch` makes it). ``active`` while it records."""

    def __init__(self, trainer: Any, *, sink: Sink, facts: TrlRunFacts) -> None:
        self.trainer, self.sink, self.facts = trainer, sink, facts
        self.kind, self.rule, self.max_points = facts.kind, facts.rule, facts.max_points
        self.stopped_because: str | None = None
        self.snapshots = 0
        self.busy_secs = 0.0
        """Seconds the hook spent on its own work (the wrapped TRL calls not included), sink included."""
        self._wrapped: dict[str, Any] = {}
        self._closed = False
        self._capture: tuple[torch.Tensor, torch.Tensor | None] | None = None
        self._in_loss = 0
        self._loss_calls = 0
        self._rewards: torch.Tensor | None = None
        self._generations: dict[int, Generation] = {}
        self._generation_count = 0
        self._completions_seen = 0
        self._texts = TokenTexts(tokenizer_of(trainer))
        accelerator = getattr(trainer, "accelerator", None)
        self.rank = int(getattr(accelerator, "process_index", 0))
        self.world_size = int(getattr(accelerator, "num_processes", 1))

    @property
    def active(self) -> bool:
        return bool(self._wrapped) and self.stopped_because is None

    # ---- wrapping -------------------------------------------------------------------------------

    def wrap(self) -> None:
        trainer = self.trainer
        originals = {name: getattr(trainer, name) for name in _METHODS}

        def _compute_loss(model: Any, inputs: dict[str, Any]) -> Any:
            recording = self.active and self._wants(inputs)
            metrics_before = self._metric_lengths() if recording else {}
            self._in_loss += 1
            self._loss_calls += 1
            try:
                loss = originals["_compute_loss"](model, inputs)
            finally:
                self._in_loss -= 1
                captured, self._capture = self._capture, None
            if recording and captured is None:
                self._stop("_compute_loss did not call _get_per_token_logps_and_entropies: the loss moved")
            elif recording and captured is not None:
                self._guarded(self._record, inputs, captured, metrics_before)
            return loss

        def _get_per_token_logps_and_entropies(*args: Any, **kwargs: Any) -> Any:
            result = originals["_get_per_token_logps_and_entropies"](*args, **kwargs)
            if self._in_loss and self._capture is None and self.active:
                logps, entropies = result[0], result[1]
                self._capture = (logps, entropies)
            return result

        def _calculate_rewards(*args: Any, **kwargs: Any) -> Any:
            rewards_per_func = originals["_calculate_rewards"](*args, **kwargs)
            self._rewards = rewards_per_func
            return rewards_per_func

        def _generate_and_score_completions(inputs: Any) -> Any:
            self._rewards = None
            output = originals["_generate_and_score_completions"](inputs)
            rewards, self._rewards = self._rewards, None
            if self.active and self.trainer.model.training and isinstance(output, dict):
                self._guarded(self._tell_generation, output, rewards)
            return output

        def compute_loss(*args: Any, **kwargs: Any) -> Any:
            calls = self._loss_calls
            loss = originals["compute_loss"](*args, **kwargs)
            if self.active and self._loss_calls == calls and self.trainer.model.training:
                self._stop(
                    f"{type(self.trainer).__name__}.compute_loss did not go through _compute_loss (a fused or "
                    "custom loss path, such as the liger kernel's): its tokens are not recorded"
                )
            return loss

        wrappers = {
            "_compute_loss": _compute_loss,
            "_get_per_token_logps_and_entropies": _get_per_token_logps_and_entropies,
            "_calculate_rewards": _calculate_rewards,
            "_generate_and_score_completions": _generate_and_score_completions,
            "compute_loss": compute_loss,
        }
        for name, wrapper in wrappers.items():
            setattr(trainer, name, wrapper)
        self._wrapped = wrappers

    def unwrap(self) -> None:
        """Bring the class's methods back (delete our instance attributes)."""
        for name, wrapper in self._wrapped.items():
            if vars(self.trainer).get(name) is wrapper:
                delattr(self.trainer, name)
        self._wrapped = {}

    def close(self) -> None:
        """Unwrap and close the sink (if it has ``close()``), once. Training end does it, and a stop."""
        self.unwrap()
        if self._closed:
            return
        self._closed = True
        close = getattr(self.sink, "close", None)
        if callable(close):
            try:
                close()
            except Exception as error:  # the hook must never stop training
                if self.stopped_because is None:
                    self.stopped_because = f"closing the sink: {type(error).__name__}: {error}"
                    say(f"recording stopped: {self.stopped_because}; training goes on")

    def _stop(self, reason: str) -> None:
        if self.stopped_because is None:
            self.stopped_because = reason
            say(f"recording stopped: {reason}; training goes on")
        self.close()

    def _guarded(self, function: Callable[..., None], *args: Any) -> None:
        start = time.perf_counter()
        try:
            with torch.no_grad():
                function(*args)
        except PlaneWatchError as error:
            self._stop(str(error))
        except Exception as error:  # the hook must never stop training
            self._stop(f"{type(error).__name__}: {error}")
        finally:
            self.busy_secs += time.perf_counter() - start

    # ---- generation facts -----------------------------------------------------------------------

    def _tell_generation(self, output: dict[str, Any], rewards_per_func: torch.Tensor | None) -> None:
        trainer = self.trainer
        local = int(output["completion_ids"].shape[0])
        if rewards_per_func is None:
            raise PlaneWatchError("_calculate_rewards was not called while completions were scored; rewards unknown")
        weights = trainer.reward_weights.to(rewards_per_func.device)
        rewards = (rewards_per_func * weights.unsqueeze(0)).nansum(dim=1)  # TRL's own weighted sum
        rewards[torch.isnan(rewards_per_func).all(dim=1)] = torch.nan
        total = int(rewards.shape[0])
        start = self.rank * local
        index = self._generation_count
        completion = self._completions_seen + start + np.arange(local, dtype=np.int64)
        self._generations[index] = Generation(
            index=index,
            reward=rewards[start : start + local].float().cpu().numpy(),
            completion_index=completion,
            group_index=completion // int(trainer.num_generations),
        )
        for old in [key for key in self._generations if key < index - 1]:
            del self._generations[old]
        self._generation_count += 1
        self._completions_seen += total
        device = output["completion_ids"].device
        output[ROW_KEY] = torch.arange(local, device=device, dtype=torch.int64) + index * ROW_STRIDE

    # ---- a snapshot -----------------------------------------------------------------------------

    def _wants(self, inputs: Any) -> bool:
        return bool(self.trainer.model.training) and isinstance(inputs, dict) and ROW_KEY in inputs

    def _metric_lengths(self) -> dict[str, int]:
        metrics = getattr(self.trainer, "_metrics", {}).get("train", {})
        return {name: len(metrics.get(name, ())) for name in self.rule.metric_names}

    def _trl_logged(self, before: Mapping[str, int]) -> dict[str, float]:
        metrics = getattr(self.trainer, "_metrics", {}).get("train", {})
        logged = {}
        for name, length in before.items():
            values = metrics.get(name, ())
            if len(values) == length + 1:
                logged[name] = float(values[-1])
        return logged

    def _record(
        self,
        inputs: dict[str, Any],
        captured: tuple[torch.Tensor, torch.Tensor | None],
        metrics_before: Mapping[str, int],
    ) -> None:
        """One ``_compute_loss`` call to the sink (:mod:`.capture`): host tensors that fit the budget
        as they are, to be reduced where the sink finishes them (:class:`~.capture.LossTensors`), the
        others reduced here, on their device, and copied off once (:func:`~.capture.host_points`)."""
        per_token_logps, entropies = captured
        if entropies is None:
            raise PlaneWatchError("_compute_loss asked for no entropies (compute_entropy=False): another TRL version?")
        tensors = LossTensors.of(inputs, per_token_logps, entropies)
        rloo_on_policy = self.kind == "rloo" and self._rloo_on_policy()
        points: HostPoints | LossTensors | None = tensors.on_host() if tensors.slots <= self.max_points else None
        if points is None:
            points = host_points(
                tensors, kind=self.kind, rule=self.rule, max_points=self.max_points, rloo_on_policy=rloo_on_policy
            )
        keys = points.row_keys
        trainer = self.trainer
        call = LossCall(
            points=points,
            generation=self._generations.get(int(keys[0]) // ROW_STRIDE) if len(keys) else None,
            rloo_on_policy=rloo_on_policy,
            step=int(trainer.state.global_step) + 1,
            micro_step=int(getattr(trainer, "_step", 0)),
            iteration=self._iteration(),
            latest_generation=self._generation_count - 1,
            rank=self.rank,
            world_size=self.world_size,
            trl_logged=self._trl_logged(metrics_before),
        )
        self.snapshots += 1
        take_call = getattr(self.sink, "take_call", None)
        if callable(take_call):  # the sink finishes the call where it records (the default sink's process)
            take_call(call)
        else:
            self.sink(finish(call, self.facts, self._texts))

    def _iteration(self) -> int:
        """Which of ``num_iterations`` passes over the generation batch this micro-step is (GRPO's mu)."""
        trainer, args = self.trainer, self.trainer.args
        generate_every = args.steps_per_generation * trainer.num_iterations
        return int(getattr(trainer, "_step", 0) % generate_every) // int(args.steps_per_generation)

    def _rloo_on_policy(self) -> bool:
        """RLOOTrainer's pi_old is pi_theta: one iteration, and each generation batch within one optimizer step."""
        trainer, args = self.trainer, self.trainer.args
        return bool(
            trainer.num_iterations == 1
            and args.gradient_accumulation_steps % (args.steps_per_generation * trainer.num_iterations) == 0
        )


# ---- what watch() reads from the trainer --------------------------------------------------------------


def _signature_problem(trainer: Any, name: str) -> str | None:
    """Why the trainer's ``name`` is not the method this module mirrors (None when it is)."""
    method = getattr(type(trainer), name, None)
    if not callable(method) or not callable(getattr(trainer, name, None)):
        return f"{type(trainer).__name__} has no method {name}"
    expected = _SIGNATURES.get(name)
    if expected is None:
        return None
    try:
        parameters = list(inspect.signature(method).parameters)[1:]  # past self
    except (TypeError, ValueError):
        return f"{type(trainer).__name__}.{name} has no readable signature"
    if tuple(parameters[: len(expected)]) != expected:
        return f"{type(trainer).__name__}.{name}({', '.join(parameters)}) is not {name}({', '.join(expected)})"
    return None


def _rule(trainer: Any, kind: Literal["grpo", "rloo"]) -> TrlClipRule:
    """The run's clip rule, from the trainer's own fields (the ones ``_compute_loss`` reads)."""
    if kind == "rloo":
        return TrlClipRule(
            loss_type="rloo",
            epsilon_low=float(trainer.epsilon_low),
            epsilon_high=float(trainer.epsilon_high),
            importance_sampling_level="sequence",
            sequence_ratio="sum",
        )
    delta = getattr(trainer.args, "delta", None)
    return TrlClipRule(
        loss_type=str(trainer.loss_type),
        epsilon_low=float(trainer.epsilon_low),
        epsilon_high=float(trainer.epsilon_high),
        delta=None if delta is None else float(delta),
        importance_sampling_level=trainer.importance_sampling_level,
    )


def _facts(
    trainer: Any,
    kind: Literal["grpo", "rloo"],
    rule: TrlClipRule,
    max_points: int,
    plane_epochs: KeepSchedule | None = None,
) -> TrlRunFacts:
    """What a recording says about the run, read once: the versions and the config fields that shape the plane."""
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for package in ("trl", "transformers", "accelerate", "torch", "ppg-viz"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = "unknown"
    args = trainer.args
    names = (
        "num_iterations",
        "num_generations",
        "steps_per_generation",
        "gradient_accumulation_steps",
        "per_device_train_batch_size",
        "generation_batch_size",
        "max_completion_length",
        "beta",
        "learning_rate",
        "scale_rewards",
        "top_entropy_quantile",
        "off_policy_mask_threshold",
        "normalize_advantages",
        "temperature",
        "use_vllm",
    )
    config = {name: getattr(args, name) for name in names if hasattr(args, name)}
    config.update(
        loss_type=rule.loss_type,
        epsilon=rule.epsilon_low,
        epsilon_high=rule.epsilon_high,
        delta=rule.delta,
        importance_sampling_level=rule.importance_sampling_level,
        world_size=int(getattr(trainer.accelerator, "num_processes", 1)),
    )
    library = "trl.GRPOTrainer" if kind == "grpo" else "trl.RLOOTrainer"
    return TrlRunFacts(
        library=library, versions=versions, rule=rule, config=config, seed=int(args.seed), max_points=max_points,
        plane_epochs=plane_epochs,
    )  # fmt: skip
