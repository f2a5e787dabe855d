"""An epoch's value fit (Algorithm 1, line 15) and the record of the whole epoch, as plain functions."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ppg_core.epoch_batch import TrainingBatch, explained_variance
from ppg_core.networks import GaussianPolicy
from ppg_core.plane import ClipRule
from ppg_core.policy_update import PolicyUpdate
from ppg_core.records import EpochRecord, frozen_array
from ppg_core.rollout import NonFiniteError, Rollout


def timed_value_fit(
    value: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: TrainingBatch, steps: int, epoch: int
) -> tuple[tuple[float, float, int], float]:
    """:func:`fit_value`, and the seconds it took."""
    started = time.perf_counter()
    fitted = fit_value(value, optimizer, batch, steps, epoch)
    return fitted, time.perf_counter() - started


def fit_value(
    value: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: TrainingBatch, steps: int, epoch: int
) -> tuple[float, float, int]:
    """Line 15: all ``steps`` value steps of MSE to the rewards-to-go, also after an early stop;
    ``(loss before, loss after, steps taken)``."""
    loss_before = float(np.mean((batch.values - batch.returns.numpy()) ** 2))
    steps_taken = 0
    for _ in range(steps):
        loss = (value(batch.observations) - batch.returns).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        steps_taken += 1
    with torch.no_grad():
        loss_after = float((value(batch.observations) - batch.returns).square().mean())
    if not math.isfinite(loss_after):
        raise NonFiniteError(f"the value loss is {loss_after} at epoch {epoch}")
    return loss_before, loss_after, steps_taken


def epoch_record(
    epoch: int,
    env_steps: int,
    last_update: int,
    rollout: Rollout,
    batch: TrainingBatch,
    update: PolicyUpdate,
    value_fit: tuple[tuple[float, float, int], float],
    policy: GaussianPolicy,
    rule: ClipRule,
    *,
    times: tuple[float, float, float, float, float],
) -> EpochRecord:
    """The epoch's record, from its roll-out, its policy update and value fit, and its clock
    readings ``(epoch start, roll-out end, policy seconds, update end, run start)``."""
    epoch_started, rollout_done, policy_secs, update_done, started = times
    (value_before, value_after, value_steps), value_secs = value_fit
    first, last = update.first, update.last
    upper, lower = last.counts.clipped(rule)
    epoch_secs = time.perf_counter() - epoch_started
    return EpochRecord(
        epoch=epoch,
        env_steps=env_steps,
        last_update=last_update,
        episode_returns=frozen_array(rollout.episode_returns),
        episode_lengths=frozen_array(rollout.episode_lengths),
        stop_iteration=update.steps,
        early_stopped=update.early_stopped,
        value_loss_before=value_before,
        value_loss_after=value_after,
        value_steps=value_steps,
        explained_variance=explained_variance(batch.values, batch.returns.numpy()),
        policy_std=float(torch.exp(policy.log_std.detach()).mean()),
        entropy=last.entropy,
        kl_k1=last.kl_k1,
        kl_exact=last.kl_exact,
        clipped_fraction=(upper + lower) / last.counts.total,
        objective_before=first.objective,
        objective_after=last.objective,
        steps_per_second=rollout.rewards.size / epoch_secs,
        epoch_secs=epoch_secs,
        wall_secs=time.perf_counter() - started,
        rollout_secs=rollout_done - epoch_started,
        update_secs=update_done - rollout_done,
        policy_secs=policy_secs,
        value_secs=value_secs,
        policy_state={name: frozen_array(value.detach().numpy().copy()) for name, value in policy.state_dict().items()},
        simulator_states=None if rollout.simulator_states is None else frozen_array(rollout.simulator_states),
    )
