"""The what-if lab's engine: re-run a kept epoch's policy iterations under other rules.

A kept epoch (``batches/epoch_XXXXX.pt`` in a run folder) holds the roll-out batch,
theta_old and the policy optimizer's state before the first step. Re-running it with the
run's own settings reproduces the recorded snapshots (bit for bit on the machine that ran
the epoch, to float rounding on another; iteration 0 has d exactly 0 on every machine,
since pi_old is evaluated here, by the same forward pass as iteration 0); with another algorithm,
other bounds, another target KL (or none) it shows what those would have done to the
same samples.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ppg_core.algorithms import AlgorithmName, algorithm
from ppg_core.networks import PolicySpec, adam, build_policy, set_learning_rate
from ppg_core.policy_update import PolicyBatch, Snapshot, policy_iterations
from ppg_core.settings import ConfigError, Settings


@dataclass(frozen=True)
class KeptEpoch:
    epoch: int
    algo: AlgorithmName
    env: str
    settings: Settings
    state: dict[str, Any]

    @property
    def samples(self) -> int:
        return int(self.state["advantages"].shape[0])


def load_kept_epoch(path: Path) -> KeptEpoch:
    """Read a kept epoch in torch's weights-only mode (opening it never runs code)."""
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such kept epoch; see the run folder's batches/") from None
    except Exception as error:
        raise ConfigError(f"{path} is not a readable kept epoch ({type(error).__name__})") from error
    return KeptEpoch(int(state["epoch"]), state["algo"], state["env"], Settings(**state["settings"]), state)


def rerun_epoch(kept: KeptEpoch, *, algo: AlgorithmName | None = None, **changes: Any) -> list[Snapshot]:
    """Every snapshot of the epoch's policy iterations, re-run from theta_old.

    Args:
        kept: from :func:`load_kept_epoch`.
        algo: another objective (default: the run's).
        changes: Settings fields to change: upper, lower, clip_ratio, target_kl (None: no
            early stop), max_iterations, pi_lr.

    Raises:
        SettingsError: a changed setting is out of its range (nothing runs).
    """
    state = kept.state
    settings = dataclasses.replace(kept.settings, **changes).validate()
    policy = build_policy(PolicySpec.of_state(state), state["obs_dim"], state["act_dim"])
    policy.load_state_dict(state["policy"])
    optimizer = adam(policy.parameters(), lr=settings.pi_lr)
    # A copy: Adam's load_state_dict keeps the given tensors and step() updates them in
    # place, which would make a second re-run of the same kept epoch start from the first's end.
    optimizer.load_state_dict(copy.deepcopy(state["policy_optimizer"]))
    set_learning_rate(optimizer, settings.pi_lr)
    # The policy is at theta_old, so the first iteration's forward pass is pi_old, on this
    # machine: the stored logp_old (another machine's rounding, perhaps) is not read, and
    # iteration 0 has d exactly 0 wherever the epoch is re-run.
    batch = PolicyBatch(observations=state["observations"], actions=state["actions"], advantages=state["advantages"])
    snapshots: list[Snapshot] = []
    policy_iterations(
        policy, optimizer, batch, algo=algorithm(algo or kept.algo), settings=settings, on_snapshot=snapshots.append
    )
    return snapshots
