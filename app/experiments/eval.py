"""Evaluating trained models the way the paper's Table 1 did: 100 episodes per model.

Each model is evaluated twice, with the stochastic policy (actions sampled from
``N(mu(s), std)``, as in training) and with its mean action ``mu(s)``. Beside the run:

- ``eval.csv``: one row per episode: mode, episode, return, length;
- ``eval.json``: per mode the mean and std of the returns and lengths, the policy's
  differential entropy per action dimension (docs/algorithms.md; state-independent, so the
  entropy of the model itself), the evaluation seed and the checkpoint's epoch;
- ``eval.rrd`` with ``--record N``: the first N episodes of each mode as robot frames, PNGs
  from the env's headless ``rgb_array`` renderer through the robot panel's camera (it follows
  the torso, the robot filling the frame: :class:`ppg_viz.robot.RobotCamera`), under
  ``eval/<mode>/episode_<k>/camera``.

Seeded: episode k of a model resets its env with a seed from ``(seed, k)`` and draws its
action noise from a generator of ``(seed, k)``, so the same command gives the same numbers.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from .manifest import GridInputError

if TYPE_CHECKING:
    from ppg_core.networks import GaussianPolicy

Mode = Literal["stochastic", "mean"]
MODES: tuple[Mode, ...] = ("stochastic", "mean")
MODE_LABELS: dict[Mode, str] = {"stochastic": "stochastic policy", "mean": "mean action"}


@dataclass(frozen=True)
class Episode:
    mode: Mode
    episode: int
    episode_return: float
    length: int


def load_policy(run_dir: Path) -> tuple[Any, GaussianPolicy, int]:
    """``(TrainConfig, GaussianPolicy, epochs_done)`` from a run folder's ``checkpoints/last.pt``."""
    from ppg_core.config import ConfigError
    from ppg_core.envs import env_spaces
    from ppg_core.networks import build_policy
    from ppg_core.run_files import RunFiles

    if not run_dir.exists():
        raise GridInputError(f"eval {run_dir}: no such folder; pass run folders, e.g. GRID_DIR/runs/*/*/s*")
    if not run_dir.is_dir():
        raise GridInputError(f"eval {run_dir}: a file, not a run folder; pass run folders, e.g. GRID_DIR/runs/*/*/s*")
    if not (run_dir / "checkpoints" / "last.pt").is_file():
        raise GridInputError(
            f"eval {run_dir}: no checkpoints/last.pt; pass a run folder that finished at least one epoch"
        )
    try:
        config = RunFiles.read_config(run_dir)
        state = RunFiles(run_dir).load_checkpoint()
    except ConfigError as error:
        # The run-folder reader words its errors for --resume; eval names itself instead.
        raise GridInputError(f"eval {run_dir}: {str(error).removeprefix(f'--resume {run_dir}: ')}") from None
    spaces = env_spaces(config.env)
    policy = build_policy(config.policy_spec, spaces.obs_dim, spaces.act_dim)
    policy.load_state_dict(state["policy"])
    policy.eval()
    return config, policy, int(state["epochs_done"])


def episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator]:
    """The env's reset seed and the action-noise generator of one episode."""
    sequence = np.random.SeedSequence([seed, episode])
    env_seed, noise_seed = sequence.generate_state(2)
    return int(env_seed), np.random.default_rng(int(noise_seed))


def run_episode(env: Any, policy: GaussianPolicy, mode: Mode, seed: int, episode: int, on_frame: Any = None) -> Episode:
    """One episode to its end (termination or the run's time limit); ``on_frame(step)`` after each step."""
    env_seed, noise = episode_seeds(seed, episode)
    observation, _ = env.reset(seed=env_seed)
    std = torch.exp(policy.log_std).detach().numpy()
    total, steps, done = 0.0, 0, False
    while not done:
        with torch.no_grad():
            mean, _ = policy(torch.as_tensor(observation, dtype=torch.float32)[None])
        action = mean[0].numpy()
        if mode == "stochastic":
            action = action + std * noise.standard_normal(action.shape).astype(np.float32)
        observation, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        steps += 1
        done = terminated or truncated
        if on_frame is not None:
            on_frame(steps)
    return Episode(mode, episode, total, steps)


def summarise(episodes: list[Episode], entropy: float) -> dict[str, Any]:
    """Per mode: mean and std (population) of returns and lengths, and the episode count."""
    summary: dict[str, Any] = {"entropy": entropy}
    for mode in MODES:
        returns = np.array([e.episode_return for e in episodes if e.mode == mode])
        lengths = np.array([e.length for e in episodes if e.mode == mode])
        summary[mode] = {
            "episodes": int(returns.size),
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "length_mean": float(lengths.mean()),
        }
    return summary


def evaluate_run(run_dir: Path, episodes: int, seed: int, record: int) -> dict[str, Any]:
    """Evaluate one run folder and write eval.csv, eval.json (and eval.rrd); returns eval.json's content."""
    from ppg_core.envs import make_env
    from ppg_core.gaussian import gaussian_entropy

    config, policy, epochs_done = load_policy(run_dir)
    torch.set_num_threads(1)
    env = make_env(config.env, config.max_episode_steps)
    try:
        results = [run_episode(env, policy, mode, seed, k) for mode in MODES for k in range(episodes)]
    finally:
        env.close()
    entropy = float(gaussian_entropy(policy.log_std.detach()))
    summary = {
        "run_dir": str(run_dir),
        "env": config.env,
        "algo": config.algo,
        "seed": config.seed,
        "epochs_done": epochs_done,
        "eval_seed": seed,
        **summarise(results, entropy),
    }
    with open(run_dir / "eval.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["mode", "episode", "return", "length"])
        writer.writerows([e.mode, e.episode, repr(e.episode_return), e.length] for e in results)
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=1))
    if record > 0:
        record_episodes(run_dir, config, policy, seed=seed, count=min(record, episodes))
    return summary


def record_episodes(run_dir: Path, config: Any, policy: GaussianPolicy, *, seed: int, count: int) -> Path:
    """The first ``count`` episodes of each mode, re-run in a rendering env (same seeds, so the same
    episodes), as PNG frames in ``eval.rrd``; ``ppg-viz replay run_dir/eval.rrd`` shows them."""
    import gymnasium as gym
    import rerun as rr
    import rerun.blueprint as rrb

    from ppg_core.envs import quiet_native_output, register_envs
    from ppg_core.sim import probe_for

    from ..rerun.streams import APPLICATION_ID
    from ..robot import RobotCamera, encode_png

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless OpenGL for MuJoCo (osmesa fails on these machines)
    register_envs()
    with quiet_native_output():
        env = gym.make(config.env, render_mode="rgb_array", max_episode_steps=config.max_episode_steps)
        env.reset(seed=seed)  # pybullet builds the scene on the first reset; each episode resets with its own seed
    camera = RobotCamera(env, probe_for(env))  # the training view's camera: the robot fills the frame
    path = run_dir / "eval.rrd"
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=f"{run_dir.name}-eval")
    recording.save(str(path))
    recording.send_recording_name(f"eval {config.algo} {config.env} seed {config.seed}")
    # One named view per episode: the entity paths alone all end in ".../episode_0/camera".
    views = [
        rrb.Spatial2DView(origin=f"eval/{mode}/episode_{k}", name=f"{MODE_LABELS[mode]}, episode {k}")
        for mode in MODES
        for k in range(count)
    ]
    recording.send_blueprint(
        rrb.Blueprint(
            rrb.Grid(*views),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="collapsed", timeline="frame"),
            collapse_panels=False,
        )
    )
    try:
        for mode in MODES:
            for k in range(count):
                entity = f"eval/{mode}/episode_{k}/camera"

                def log_frame(step: int, entity: str = entity) -> None:
                    recording.set_time("frame", sequence=step)
                    recording.log(entity, rr.EncodedImage(contents=encode_png(camera.render()), media_type="image/png"))

                with quiet_native_output():  # pybullet prints on every render connect
                    run_episode(env, policy, mode, seed, k, on_frame=log_frame)
    finally:
        env.close()
        recording.flush()
        recording.disconnect()
    return path


def evaluate_many(run_dirs: list[Path], *, episodes: int, seed: int, record: int) -> list[dict[str, Any]]:
    """Evaluate run folders in parallel, one Ray task (1 CPU) each; Ray must be initialised."""
    import ray

    task = ray.remote(evaluate_run).options(num_cpus=1)
    return ray.get([task.remote(run_dir, episodes, seed, record) for run_dir in run_dirs])
