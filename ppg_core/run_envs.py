"""A training run's envs: new ones seeded by the epoch they start at, or brought back to where
a checkpoint left them (docs/algorithms.md, "Exact resume")."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ppg_core.checkpoints import EnvPosition
from ppg_core.config import TrainConfig
from ppg_core.records import EventKind
from ppg_core.rollout import EpisodeTracker
from ppg_core.vector_env import VectorEnv


def start_envs(
    config: TrainConfig,
    *,
    epoch: int,
    env_steps: int,
    position: EnvPosition | None,
    episodes_started: np.ndarray | None,
    starting: VectorEnv | None,
    resumed: bool,
    event: Callable[[EventKind, str], None],
) -> tuple[VectorEnv, EpisodeTracker]:
    """The envs and their episodes in flight: new, or where the checkpoint left them.

    A resume replays every env's episode so far in a new env (:class:`ppg_core.vector_env.EnvReplay`)
    and checks that it comes back to the observation the checkpoint saved: then the run
    goes on exactly as if it had never stopped. An env that does not come back (its
    dynamics are not deterministic) goes on from where the replay left it, and an event
    says the run resumed inexactly.
    """
    where = f"resumed at epoch {epoch} ({env_steps} env steps) from checkpoints/last.pt"
    if position is None:
        envs = starting or new_envs(config, epoch, wait=False)
        envs.wait_until_ready()
        if resumed:
            event("resume", where)
            event(
                "resume_inexact",
                "checkpoints/last.pt holds no env state (an older ppg-viz wrote it): the envs restart "
                "with new episodes, so the run goes on as a different run",
            )
        return envs, EpisodeTracker(config.num_envs, episodes_started=episodes_started)
    replays = position.replays
    envs = VectorEnv(
        config.env, config.max_episode_steps, [replay.seed for replay in replays],
        workers=config.workers, replays=replays,
    )  # fmt: skip
    differ = envs.not_restored
    if differ:
        event("resume", where)
        event(
            "resume_inexact",
            f"{config.env}: replaying the episode in flight did not bring env {', '.join(map(str, differ))} "
            "back to its saved observation (its dynamics are not deterministic); the run goes on from "
            "where the replay left it, so it is not the uninterrupted run",
        )
    else:
        event("resume", f"{where}, exactly: every env replayed to where it stood")
    tracker = EpisodeTracker(
        config.num_envs, episodes_started, position.episode_returns, position.episode_lengths
    )
    return envs, tracker

def new_envs(config: TrainConfig, epoch: int, *, wait: bool) -> VectorEnv:
    """New envs (no episode in flight to bring back), started at ``epoch``."""
    # Env seeds depend on the epoch the envs start at, so even a restart is reproducible.
    seeds = np.random.SeedSequence([config.seed, epoch]).generate_state(config.num_envs).tolist()
    return VectorEnv(
        config.env, config.max_episode_steps, [int(seed) for seed in seeds], workers=config.workers, wait=wait
    )
