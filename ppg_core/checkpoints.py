"""What a run saves of itself: checkpoints (to resume) and kept epochs (to re-run in the lab).

Both are plain dicts of tensors and numbers, so torch can read them back in weights-only
mode; :class:`ppg_core.run_files.RunFiles` writes and reads the files, and
:func:`ppg_core.whatif.load_kept_epoch` reads a kept epoch. The run folder's layout is in
docs/recording.md.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppg_core.config import ConfigError, TrainConfig
from ppg_core.epoch_batch import TrainingBatch
from ppg_core.networks import GaussianPolicy, ValueFunction, set_learning_rate
from ppg_core.records import Settings
from ppg_core.vector_env import EnvReplay


@dataclass(frozen=True)
class EnvPosition:
    """Where every env stands between two epochs: all the next roll-out starts from, so a
    resumed run continues as if it had never stopped (docs/recording.md, "Resuming")."""

    replays: list[EnvReplay]
    """What re-creates each env's simulator where it stands, and the observation its next
    action is drawn for (see :class:`ppg_core.vector_env.EnvReplay`)."""
    episode_returns: np.ndarray
    """``[E]`` the return so far of each env's current episode."""
    episode_lengths: np.ndarray
    """``[E]`` the steps so far of each env's current episode."""


@dataclass(frozen=True)
class Progress:
    """Where a run stands between epochs."""

    epochs_done: int
    updates_done: int
    """Iteration records emitted so far (the ``update`` of the next one)."""
    env_steps: int
    episodes_started: np.ndarray | None
    """``[E]`` episodes each env has begun (None before the first epoch)."""
    envs: EnvPosition | None = None
    """None before the first epoch, and in checkpoints of ppg-viz before exact resume."""


@dataclass(frozen=True)
class Learners:
    """The networks and their optimizers, which a checkpoint saves and a resume loads into."""

    policy: GaussianPolicy
    value: ValueFunction
    policy_optimizer: torch.optim.Optimizer
    value_optimizer: torch.optim.Optimizer


def checkpoint_state(config: TrainConfig, progress: Progress, learners: Learners, settings: Settings) -> dict[str, Any]:
    """``checkpoints/last.pt``'s content after an epoch; ``settings`` are the steered ones."""
    started = progress.episodes_started
    return {
        **_env_position_state(progress.envs),
        "torch_random_state": torch.get_rng_state(),
        "env": config.env,
        "algo": config.algo,
        "epochs_done": progress.epochs_done,
        "update": progress.updates_done,
        "env_steps": progress.env_steps,
        "episodes_started": torch.from_numpy(started.copy()) if started is not None else None,
        "policy_spec": config.policy_spec.as_dict(),
        "policy": learners.policy.state_dict(),
        "value": learners.value.state_dict(),
        "policy_optimizer": learners.policy_optimizer.state_dict(),
        "value_optimizer": learners.value_optimizer.state_dict(),
        "settings": dataclasses.asdict(settings),
        "config_settings": dataclasses.asdict(config.settings),
    }


def _env_position_state(position: EnvPosition | None) -> dict[str, Any]:
    if position is None:
        return {}
    return {
        "episode_returns_so_far": torch.from_numpy(position.episode_returns.copy()),
        "episode_lengths_so_far": torch.from_numpy(position.episode_lengths.copy()),
        "env_replays": [
            {
                "seed": replay.seed,
                "reset_random_state": replay.reset_random_state,
                "actions": torch.from_numpy(replay.actions.copy()),
                "observation": torch.from_numpy(replay.observation.copy()),
            }
            for replay in position.replays
        ],
    }


def _env_position(state: dict[str, Any]) -> EnvPosition | None:
    if "env_replays" not in state:  # a checkpoint from before exact resume
        return None
    return EnvPosition(
        replays=[
            EnvReplay(
                int(replay["seed"]),
                str(replay["reset_random_state"]),
                replay["actions"].numpy(),
                replay["observation"].numpy(),
            )
            for replay in state["env_replays"]
        ],
        episode_returns=state["episode_returns_so_far"].numpy(),
        episode_lengths=state["episode_lengths_so_far"].numpy(),
    )


def restore_checkpoint(
    state: dict[str, Any], config: TrainConfig, learners: Learners, *, run_dir: Path
) -> tuple[Progress, Settings]:
    """Load a checkpoint into ``learners``; returns where the run stands and its settings.

    Steered settings survive a resume, unless the resume's flags changed them (from what the
    checkpoint's run was started with).

    Raises:
        ConfigError: the checkpoint is of another env or algorithm.
    """
    for name in ("env", "algo"):
        if state.get(name) != getattr(config, name):
            raise ConfigError(
                f"--resume {run_dir}: its checkpoint is of --{name} {state.get(name)}, "
                f"not {getattr(config, name)}; drop --{name} or start a new run"
            )
    learners.policy.load_state_dict(state["policy"])
    learners.value.load_state_dict(state["value"])
    learners.policy_optimizer.load_state_dict(state["policy_optimizer"])
    learners.value_optimizer.load_state_dict(state["value_optimizer"])
    if "torch_random_state" in state:
        torch.set_rng_state(state["torch_random_state"])
    started = state["episodes_started"]
    position = _env_position(state)
    if started is not None:
        started = started.numpy().astype(np.int64)
        if position is None:  # the envs restart, so every env begins a new episode
            started = started + 1
    progress = Progress(
        epochs_done=int(state["epochs_done"]),
        updates_done=int(state["update"]),
        env_steps=int(state["env_steps"]),
        episodes_started=started,
        envs=position,
    )
    steered = Settings(**state["settings"])
    saved_from_config = state["config_settings"]
    from_config = dataclasses.asdict(config.settings)
    changed = {key: value for key, value in from_config.items() if saved_from_config.get(key) != value}
    settings = dataclasses.replace(steered, **changed)
    set_learning_rate(learners.policy_optimizer, settings.pi_lr)
    return progress, settings


def kept_epoch_state(
    config: TrainConfig,
    batch: TrainingBatch,
    learners: Learners,
    settings: Settings,
    *,
    epoch: int,
    obs_dim: int,
    act_dim: int,
) -> dict[str, Any]:
    """``batches/epoch_XXXXX.pt``: what the what-if lab needs to re-run this epoch's policy
    iterations exactly: the batch, theta_old, and the policy optimizer's state before the
    first step. Call it before the policy iterations.

    ``logp_old`` is kept for readers of the file (log pi_old(a|s) on the machine that ran the
    epoch); a re-run does not read it but evaluates theta_old itself, so that its iteration
    0 has d exactly 0 on whatever machine re-runs it.
    """
    with torch.no_grad():
        logp_old = learners.policy.log_prob(batch.policy.observations, batch.policy.actions)
    return {
        "epoch": epoch,
        "algo": config.algo,
        "env": config.env,
        "settings": dataclasses.asdict(settings),
        "hidden_sizes": list(config.hidden_sizes),  # for readers of files from before policy_spec
        "policy_spec": config.policy_spec.as_dict(),
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "observations": batch.policy.observations,
        "actions": batch.policy.actions,
        "advantages": batch.policy.advantages,
        "logp_old": logp_old,
        "policy": {name: value.detach().clone() for name, value in learners.policy.state_dict().items()},
        "policy_optimizer": copy.deepcopy(learners.policy_optimizer.state_dict()),
    }
