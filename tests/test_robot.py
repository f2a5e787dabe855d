"""Robot clips come from the training episode itself: env 0's recorded simulator states."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import torch
from PIL import Image

from ppg_core.config import TrainConfig
from ppg_core.envs import make_env
from ppg_core.records import BaseObserver
from ppg_core.sim import probe_for
from ppg_core.trainer import Trainer
from ppg_viz.robot import RobotRenderer

from .conftest import Recorder


def train(tmp_path, env: str, **changes):
    recorder = Recorder()
    config = TrainConfig(env=env, epochs=3, steps_per_epoch=120, num_envs=2, max_iterations=3, value_iterations=2,
                         robot_every=2, robot_frames=25, **changes)  # fmt: skip
    Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    return config, recorder


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HopperBulletEnv-v0"])
def test_recorded_states_are_the_training_episode(tmp_path, env_id: str) -> None:
    config, recorder = train(tmp_path, env_id)
    recorded = {record.epoch: record.simulator_states for record in recorder.epochs}
    assert recorded[1] is None, "only every --robot-every-th epoch records"
    states = recorded[0]
    assert states is not None and states.shape[0] == config.robot_frames
    # Restoring state t in a fresh env must give the roll-out's own observation at t + 1
    # (env 0, within one episode): the clip replays what training saw, not a re-enactment.
    kept = torch.load(tmp_path / "run" / "batches" / "epoch_00000.pt", weights_only=True)
    observations = kept["observations"].numpy().reshape(-1, config.num_envs, kept["obs_dim"])[:, 0]
    batch = recorder.iterations[0].batch
    first_env = batch.env_index == 0
    episode = batch.episode_index[first_env][np.argsort(batch.step_index[first_env])]
    env = make_env(env_id, config.max_episode_steps)
    env.reset(seed=1)
    probe = probe_for(env)
    assert probe is not None
    compared = 0
    for step in range(config.robot_frames - 1):
        if episode[step + 1] != episode[step]:
            continue  # the episode ended at this step: the next observation is a reset's
        probe.restore(states[step])
        if env_id.endswith("-v5"):  # MuJoCo: the observation is qpos and qvel, so all of it must match
            np.testing.assert_allclose(env.unwrapped._get_obs(), observations[step + 1], atol=1e-5)
        else:  # Bullet: its joint part (8 body features, then joint positions and speeds, then foot contacts,
            # which need a physics step to exist)
            robot = env.unwrapped.robot
            joints = slice(8, 8 + 2 * len(robot.ordered_joints))
            np.testing.assert_allclose(robot.calc_state()[joints], observations[step + 1][joints], atol=1e-4)
        compared += 1
    assert compared >= 10
    env.close()


@pytest.mark.parametrize("env_id", ["HopperBulletEnv-v0", "Hopper-v5"])
def test_the_renderer_replays_recorded_states_and_hands_out_body_poses(tmp_path, env_id: str) -> None:
    frames: list[tuple[int, int, bytes]] = []
    clips: list[tuple[int, np.ndarray, int]] = []
    renderer = RobotRenderer(
        lambda epoch, frame, png, update, steps: frames.append((epoch, frame, png)),
        every_epochs=2,
        frames=25,
        width=80,
        height=60,
        pose_sinks=[lambda shapes, epoch, poses, seconds: clips.append((epoch, poses, len(shapes)))],
    )

    class WaitForClips(Recorder):
        def on_epoch(self, record) -> None:
            renderer.wait_idle(60)

    recorder = Recorder()
    config = TrainConfig(env=env_id, epochs=3, steps_per_epoch=120, num_envs=2, max_iterations=3,
                         value_iterations=2, robot_every=2, robot_frames=25)  # fmt: skip
    Trainer(config, run_dir=tmp_path / "run", observers=[recorder, renderer, WaitForClips()]).run()
    assert renderer.clips_requested == 2 and renderer.clips_from_states == 2
    assert [epoch for epoch, _, _ in clips] == [0, 2]
    assert sorted({epoch for epoch, _, _ in frames}) == [0, 2] and len(frames) == 50
    first, last = (np.asarray(Image.open(io.BytesIO(frames[index][2]))) for index in (0, 24))
    assert first.shape[:2] == (60, 80) and np.abs(first.astype(int) - last).mean() > 0.5, "the clip moves"
    _, poses, shapes = clips[0]
    assert poses.shape[0] == 25 and poses.shape[2] == 7 and shapes > 0
    assert np.abs(np.diff(poses[:, 0, :3], axis=0)).max() > 0, "the torso moves during the clip"


def test_the_run_end_waits_a_bounded_time_for_the_last_clip_and_says_it_was_cut(tmp_path) -> None:
    frames: list[int] = []
    cut: list[str] = []
    renderer = RobotRenderer(lambda epoch, frame, png, update, steps: frames.append(frame), every_epochs=1,
                             frames=100, width=80, height=60, end_wait_secs=0.5)  # fmt: skip
    renderer.on_cut = cut.append
    config = TrainConfig(env="HopperBulletEnv-v0", epochs=1, steps_per_epoch=120, num_envs=1, max_iterations=2,
                         value_iterations=2, robot_every=1, robot_frames=100)  # fmt: skip
    ended: list[float] = []
    # Observers are told in order: the clock before the renderer and the one after it.
    Trainer(config, run_dir=tmp_path / "run", observers=[Clock(ended), renderer, Clock(ended)]).run()
    # The process needs seconds to start and 100 frames take 2.5 s more: half a second is not
    # enough, so the clip is cut, and the renderer lets the run go soon after its bound.
    assert ended[1] - ended[0] < 2.5, f"the renderer held the run's end {ended[1] - ended[0]:.1f} s"
    assert len(cut) == 1 and f"was cut at the run's end: {len(frames)} of its 100 frames" in cut[0], cut
    assert len(frames) < 100


class Clock(BaseObserver):
    """Notes when the run's end reaches it."""

    def __init__(self, times: list[float]) -> None:
        self.times = times

    def on_run_end(self) -> None:
        self.times.append(time.perf_counter())
