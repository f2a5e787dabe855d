"""The one frozen configuration of a training run, documented field by field.

Defaults are the paper's (Algorithm 1 and Section "Algorithms and Settings"); where the
paper is silent, Spinning Up's PyTorch PPO/VPG decides, as the paper says its code follows
Spinning Up. The app parses this with tyro; the core never parses anything.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, get_args

from typing_extensions import Doc

# The names and defaults, not the algorithms and networks: the config (and the CLI's checks of
# bad input) loads without torch.
from ppg_core.choices import DEFAULT_POLICY_ITERATIONS, Activation, AlgorithmName
from ppg_core.settings import SETTING_RANGES, ConfigError, KeepSchedule, Settings, setting_default, setting_help

if TYPE_CHECKING:
    from ppg_core.networks import PolicySpec

__all__ = ["ConfigError", "TrainConfig", "usable_cores"]


@dataclass(frozen=True)
class TrainConfig:
    """Train VPG, PPO or PPG (Byun, Kim and Wang, AAAI 2021) on a gymnasium env."""

    env: str = "AntBulletEnv-v0"
    """Gymnasium env id with a Box action space, e.g. AntBulletEnv-v0, HopperBulletEnv-v0, Ant-v5, Hopper-v5."""

    algo: AlgorithmName = "ppg"
    """Objective: ppg (clipped in the advantage-policy plane), ppo (clipped ratio), vpg (one step), ppg-nclip (PPG without clipping: VPG with many steps), ppo-nclip (PPO without clipping: r A)."""

    seed: int = 10000
    """Seed of networks, action noise and envs. The paper's seeds are 10000 ... 10009."""

    epochs: int | None = None
    """Number of epochs (roll-out + update). Default: total-steps / steps-per-epoch. Give this or total-steps, not both."""

    total_steps: int | None = None
    """Environment steps to train for. Default: the paper's budget, 4M for Bullet envs, 20M for MuJoCo, 1M otherwise."""

    steps_per_epoch: int = 4000
    """Roll-out size N per epoch, over all envs together (must divide by num-envs)."""

    num_envs: int = 4
    """Envs stepped in parallel; each collects steps-per-epoch / num-envs steps per epoch and has its own seed. Results depend on this, not on num-workers."""

    num_workers: int | None = None
    """Processes that step the envs. Default: min(num-envs, usable CPU cores). 1 steps them in this process."""

    max_episode_steps: int = 1000
    """Time limit per episode; a cut there is a truncation and bootstraps with V (Spinning Up's max_ep_len)."""

    gamma: float = 0.99
    """Discount factor, in (0, 1]."""

    gae_lambda: float = 0.97
    """GAE lambda, in [0, 1]."""

    # The steerable settings: type, default and help from their one declaration (ppg_core.settings).
    max_iterations: Annotated[int | None, Doc(setting_help("max_iterations"))] = None

    value_iterations: int = 80
    """Full-batch value-function steps per epoch; always all of them, also after an early stop."""

    pi_lr: Annotated[float, Doc(setting_help("pi_lr"))] = setting_default("pi_lr")

    vf_lr: float = 1e-3
    """Adam learning rate of the value function (full batch)."""

    upper: Annotated[float, Doc(setting_help("upper"))] = setting_default("upper")

    lower: Annotated[float, Doc(setting_help("lower"))] = setting_default("lower")

    clip_ratio: Annotated[float, Doc(setting_help("clip_ratio"))] = setting_default("clip_ratio")

    target_kl: Annotated[float | None, Doc(setting_help("target_kl"))] = setting_default("target_kl")

    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of both the policy-mean and the value MLPs."""

    activation: Activation = "tanh"
    """Nonlinearity of both MLPs' hidden layers (the paper's: tanh)."""

    log_std_init: float = -0.5
    """Initial state-independent log std of the policy (std 0.607, entropy 0.919 per dimension)."""

    robot_every: int = 10
    """Every k-th epoch, env 0 records its simulator state after each of the first --robot-frames steps
    (a few native calls, tens of microseconds a step), so the robot panel can replay the training episode
    (0: never)."""

    robot_frames: int = 100
    """How many steps of simulator state one robot clip holds."""

    checkpoint_every: int = 10
    """Keep a numbered checkpoint every this many epochs; the latest epoch is always kept as last.pt."""

    batch_first_epochs: int = 3
    """The run folder keeps the roll-out batch, theta_old and the optimizer state of the first epochs (batches/), for the what-if lab ..."""

    batch_every_epochs: int = 50
    """... and of every k-th epoch after them (about 0.6 MB each for 4000 Ant samples)."""

    out: Path | None = None
    """Run folder. Default: a new folder runs/<env>_<algo>_s<seed>_<time>. Must be new or empty unless resuming."""

    resume: Path | None = None
    """Continue the run in this folder from its last checkpoint, appending to its files."""

    torch_threads: int = 1
    """Threads torch uses for the policy and value updates. One by default: a 64x64
    network's full-batch updates over 4000 samples gain little from more, lose badly when
    the cores are busy (env workers, a browser, a grid: on a loaded 2-core machine 160
    value steps took 2 s with one thread and 45 s with two), and sums split over another
    number of threads round differently, so one thread gives the same run on every machine."""

    # ---- derived values (never written at run time) -----------------------------------

    @property
    def policy_iterations(self) -> int:
        """n of Algorithm 1: 1 for VPG, 80 otherwise, unless set."""
        if self.max_iterations is not None:
            return self.max_iterations
        return DEFAULT_POLICY_ITERATIONS[self.algo]

    @property
    def settings(self) -> Settings:
        """The steerable settings this configuration starts the run with."""
        steered = {name: getattr(self, name) for name in SETTING_RANGES}
        return Settings(**{**steered, "max_iterations": self.policy_iterations})

    @property
    def policy_spec(self) -> PolicySpec:
        """The policy network this run builds (:func:`ppg_core.networks.build_policy`)."""
        from ppg_core.networks import PolicySpec

        return PolicySpec(self.hidden_sizes, self.activation, self.log_std_init)

    @property
    def batch_schedule(self) -> KeepSchedule:
        """The epochs whose batch the run folder keeps (batches/)."""
        return KeepSchedule(self.batch_first_epochs, self.batch_every_epochs)

    @property
    def steps_per_env(self) -> int:
        return self.steps_per_epoch // self.num_envs

    @property
    def workers(self) -> int:
        return self.num_workers if self.num_workers is not None else min(self.num_envs, usable_cores())

    def total_epochs(self, default_total_steps: int) -> int:
        """Epochs to run: ``epochs`` if set, else ``ceil(total_steps / steps_per_epoch)``."""
        if self.epochs is not None:
            return self.epochs
        total = self.total_steps if self.total_steps is not None else default_total_steps
        return math.ceil(total / self.steps_per_epoch)

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first problem and its fix (a :class:`ppg_core.settings.SettingsError`
        for a steerable setting, in the wording every form uses)."""
        if self.algo not in get_args(AlgorithmName):
            raise ConfigError(f"--algo {self.algo!r} is unknown: choose one of {', '.join(get_args(AlgorithmName))}")
        problems = [
            (self.steps_per_epoch <= 0, f"--steps-per-epoch must be positive, got {self.steps_per_epoch}"),
            (self.num_envs <= 0, f"--num-envs must be positive, got {self.num_envs}"),
            (
                self.num_workers is not None and self.num_workers <= 0,
                f"--num-workers must be positive, got {self.num_workers}",
            ),
            (self.epochs is not None and self.epochs <= 0, f"--epochs must be positive, got {self.epochs}"),
            (
                self.total_steps is not None and self.total_steps <= 0,
                f"--total-steps must be positive, got {self.total_steps}",
            ),
            (
                self.epochs is not None and self.total_steps is not None,
                "give --epochs or --total-steps, not both",
            ),
            (
                self.steps_per_epoch > 0 and self.num_envs > 0 and self.steps_per_epoch % self.num_envs != 0,
                f"--steps-per-epoch {self.steps_per_epoch} does not divide by --num-envs {self.num_envs}: pick values so that it does",
            ),
            (self.max_episode_steps <= 0, f"--max-episode-steps must be positive, got {self.max_episode_steps}"),
            (not 0 < self.gamma <= 1, f"--gamma must be in (0, 1], got {self.gamma}"),
            (not 0 <= self.gae_lambda <= 1, f"--gae-lambda must be in [0, 1], got {self.gae_lambda}"),
            (self.value_iterations < 0, f"--value-iterations must be >= 0, got {self.value_iterations}"),
            (not math.isfinite(self.vf_lr) or self.vf_lr <= 0, f"--vf-lr must be a positive number, got {self.vf_lr}"),
            (any(size <= 0 for size in self.hidden_sizes), f"--hidden-sizes must be positive, got {self.hidden_sizes}"),
            (
                self.activation not in get_args(Activation),
                f"--activation must be one of {', '.join(get_args(Activation))}, got {self.activation!r}",
            ),
            (self.robot_every < 0, f"--robot-every must be >= 0 (0: no robot clips), got {self.robot_every}"),
            (self.robot_frames <= 0, f"--robot-frames must be positive, got {self.robot_frames}"),
            (self.checkpoint_every <= 0, f"--checkpoint-every must be positive, got {self.checkpoint_every}"),
            (self.batch_first_epochs < 0, f"--batch-first-epochs must be >= 0, got {self.batch_first_epochs}"),
            (self.batch_every_epochs <= 0, f"--batch-every-epochs must be positive, got {self.batch_every_epochs}"),
            (
                self.torch_threads <= 0,
                f"--torch-threads must be positive, got {self.torch_threads}",
            ),
        ]
        for failed, message in problems:
            if failed:
                raise ConfigError(message)
        self.settings.validate()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: paths as strings, tuples as lists."""
        data = dataclasses.asdict(self)
        for key, value in data.items():
            if isinstance(value, Path):
                data[key] = str(value)
            elif isinstance(value, tuple):
                data[key] = list(value)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a file of another version)."""
        names = {field.name for field in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"config has unknown fields {sorted(unknown)}: it was written by another ppg-viz version")
        values = dict(data)
        for key in ("out", "resume"):
            if values.get(key) is not None:
                values[key] = Path(values[key])
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        if values.get("torch_threads", 1) is None:  # older files: "the usable cores", now one thread
            values["torch_threads"] = 1
        return cls(**values)


def usable_cores() -> int:
    """CPU cores this process may run on (respects affinity and container limits)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)
