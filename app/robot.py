"""The robot panel: headless-rendered clips of the training episodes, made in a worker process.

On the epochs that record them (``--robot-every``), env 0 of the training run captures its
simulator state after each of the epoch's first ``--robot-frames`` steps
(:mod:`ppg_core.sim`, about 30 us a step). The renderer process restores its own copy
of the env to each recorded state and renders it with the engine's headless renderer
(pybullet's TinyRenderer; MuJoCo through EGL), and reads the robot's body poses for the
control room's 3D view. So the clip is the training episode itself, not a re-enactment.
For an env without a probe it falls back to running the policy's mean action.

The process runs at the lowest CPU priority, so on a busy machine it only uses time the
trainer leaves idle, and a clip still in progress makes the next request be skipped rather
than queued: rendering never stalls training. A render process that dies (killed, or its
renderer crashed) is reported once, through ``on_lost``; training goes on without clips.
At the run's end a clip still rendering gets ``end_wait_secs`` to finish (a 100-frame clip
takes about 2.5 s on an idle core), then the process is stopped: the frames made so far stay
in run.rrd, and ``on_cut`` says what the last clip lacks. Nobody waits for a picture longer
than for the run to save itself.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppg_core.records import BaseObserver, EpochRecord, RunInfo
from ppg_core.sim import Shape, SimulatorProbe, robot_bounds

FrameSink = Callable[[int, int, bytes, int, int], None]
"""``(epoch, frame, png, update, env_steps)``."""

PoseSink = Callable[[list[Shape], int, np.ndarray, float], None]
"""``(shapes, epoch, body poses [frames, bodies, 7], seconds per frame)``, once per finished clip."""


@dataclass(frozen=True)
class ClipRequest:
    epoch: int
    update: int
    env_steps: int
    policy_state: dict[str, np.ndarray]
    states: np.ndarray | None
    """``[frames, state_size]`` recorded simulator states to replay, or None (run the policy)."""


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame[..., :3])).save(buffer, format="PNG", optimize=False, compress_level=6)
    return buffer.getvalue()


FRAME_FILL = 0.75
"""The share of the frame's width or height (whichever binds) the robot spans at its first pose."""
ELEVATION_DEGREES = -15.0
"""How far the camera looks down: a walker seen nearly from the side, an Ant's legs apart."""
BULLET_FOV_DEGREES = 60.0
"""pybullet-envs' render camera's vertical field of view (``env_bases.render``)."""


class RobotCamera:
    """Renders an env's robot from a camera that follows its torso, at a distance fitted to its body.

    The simulators' own cameras frame every robot alike: pybullet-envs looks at the torso from
    3 m, which leaves a Hopper's or a Walker2D's 1.5 m a thin figure in the top half of the frame
    (its torso is at the top of its body), and gymnasium's MuJoCo camera tracks nothing. Here
    the camera looks at the body's centre as it was when the camera was made (the robot's
    bounds, from its probe), follows the torso along the floor from there, and stands at the
    distance at which the body then fills :data:`FRAME_FILL` of the frame. An env without a
    probe keeps its own camera.
    """

    def __init__(self, env: Any, probe: SimulatorProbe | None) -> None:
        self.env = env
        self.unwrapped: Any = env.unwrapped
        self.probe = probe
        self.distance = 0.0
        """From the camera to the point it looks at (m)."""
        self.offset = np.zeros(3)
        """Body centre minus torso (m), at the pose the camera was made at."""
        self.height = 0.0
        """The height (m) the camera looks at: the body's centre's, at that pose."""
        if probe is None:
            return
        low, high = robot_bounds(probe.shapes(), probe.body_poses())
        self.offset = (low + high) / 2 - self._torso()
        self.height = float((low[2] + high[2]) / 2)
        width, height = self._frame_size()
        vertical = np.radians(self._fov_degrees()) / 2
        horizontal = np.arctan(np.tan(vertical) * width / height)
        extent = high - low
        # Across the frame the robot's longer side (it may turn), up its height; its nearest part is
        # closer to the camera than its centre by half its shorter side.
        across, depth, up = max(extent[0], extent[1]) / 2, min(extent[0], extent[1]) / 2, extent[2] / 2
        self.distance = float(max(across / np.tan(horizontal), up / np.tan(vertical)) / FRAME_FILL + depth)
        if self._mujoco and self.unwrapped.mujoco_renderer.viewer is None:
            self.env.render()  # gymnasium's renderer makes its camera at the first frame

    @property
    def _mujoco(self) -> bool:
        return hasattr(self.unwrapped, "mujoco_renderer")

    def _fov_degrees(self) -> float:
        return float(self.unwrapped.model.vis.global_.fovy) if self._mujoco else BULLET_FOV_DEGREES

    def _frame_size(self) -> tuple[int, int]:
        if self._mujoco:
            return int(self.unwrapped.width), int(self.unwrapped.height)
        return int(self.unwrapped._render_width), int(self.unwrapped._render_height)

    def _torso(self) -> np.ndarray:
        """Where the torso is now (m): the Bullet robots' render target (``body_real_xyz``, recorded
        with the state), MuJoCo's first body; a robot with neither stays where it started."""
        if self._mujoco:
            return np.array(self.unwrapped.data.xpos[1], dtype=np.float64)
        robot = self.unwrapped.robot
        if hasattr(robot, "body_real_xyz"):
            return np.array(robot.body_real_xyz, dtype=np.float64)
        return np.zeros(3)  # the pendulums: their cart runs on a fixed rail

    def render(self) -> np.ndarray:
        """``[height, width, 3]`` uint8: the robot now."""
        if self.probe is None:
            return np.asarray(self.env.render())[..., :3]
        # Along the floor with the torso; at the height of the body's centre when standing, so that
        # the floor holds still while a walker hops, and one that fell lies in the frame's lower half.
        target = self._torso() + self.offset
        target[2] = self.height
        if self._mujoco:
            import mujoco

            # A free camera looking at the target from the side; gymnasium's own looks where
            # its config says (Ant, HalfCheetah: the spot they started on).
            camera = self.unwrapped.mujoco_renderer.viewer.cam
            camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            camera.lookat[:] = target
            camera.distance, camera.elevation, camera.azimuth = self.distance, ELEVATION_DEGREES, 90.0
            return np.asarray(self.env.render())[..., :3]
        return self._bullet_frame(target)

    def _bullet_frame(self, target: np.ndarray) -> np.ndarray:
        """pybullet-envs' own ``render()``, from this camera (its TinyRenderer, headless)."""
        client = self.unwrapped._p
        width, height = self._frame_size()
        view = client.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=target.tolist(),
            distance=self.distance,
            yaw=0.0,
            pitch=ELEVATION_DEGREES,
            roll=0.0,
            upAxisIndex=2,
        )
        projection = client.computeProjectionMatrixFOV(
            fov=BULLET_FOV_DEGREES, aspect=width / height, nearVal=0.1, farVal=100.0
        )
        pixels = client.getCameraImage(width=width, height=height, viewMatrix=view, projectionMatrix=projection)[2]
        return np.reshape(np.asarray(pixels, dtype=np.uint8), (height, width, -1))[..., :3]


def _make_render_env(env_id: str, width: int, height: int, max_episode_steps: int):
    import gymnasium as gym

    from ppg_core.envs import env_family, quiet_native_output, register_envs

    register_envs()
    with quiet_native_output():
        if env_family(env_id) == "mujoco":
            env = gym.make(
                env_id, render_mode="rgb_array", width=width, height=height, max_episode_steps=max_episode_steps
            )
        else:
            env = gym.make(env_id, render_mode="rgb_array", max_episode_steps=max_episode_steps)
            unwrapped: Any = env.unwrapped  # pybullet-envs' env class, which gymnasium does not type
            if hasattr(unwrapped, "_render_width"):  # pybullet-envs: TinyRenderer's image size
                unwrapped._render_width, unwrapped._render_height = width, height
    return env


def _render_worker(requests: mp.Queue, frames_out: mp.Queue, env_id: str, policy_spec: dict[str, Any],
                   obs_dim: int, act_dim: int, frames: int, width: int, height: int, max_episode_steps: int) -> None:  # fmt: skip
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless OpenGL for MuJoCo; osmesa fails here
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the trainer's to handle; it stops us
    with contextlib.suppress(OSError):
        os.nice(19)  # only idle CPU: the trainer always comes first
    import torch

    from ppg_core.envs import quiet_native_output
    from ppg_core.networks import PolicySpec, build_policy
    from ppg_core.sim import probe_for

    torch.set_num_threads(1)
    env = _make_render_env(env_id, width, height, max_episode_steps)
    with quiet_native_output():
        env.reset(seed=0)  # pybullet builds the scene on the first reset
    probe = probe_for(env)
    camera = RobotCamera(env, probe)
    shapes = probe.shapes() if probe is not None else []
    seconds_per_frame = float(getattr(env.unwrapped, "dt", 1 / 60))
    policy = build_policy(PolicySpec.of_state({"policy_spec": policy_spec}), obs_dim, act_dim)
    while True:
        request: ClipRequest | None = requests.get()
        if request is None:
            break
        poses: list[np.ndarray] = []

        def send(frame: int, image: np.ndarray, request: ClipRequest = request) -> None:
            frames_out.put((request.epoch, frame, encode_png(np.asarray(image)), request.update, request.env_steps))

        if request.states is not None and probe is not None:
            states = request.states[:frames]
            # Body poses first (under a millisecond a state), so the 3D view gets the clip at
            # once even when the machine is busy; then the frames (about 25 ms each).
            for state in states:
                probe.restore(state)  # the training episode's own moment
                poses.append(probe.body_poses())
            frames_out.put(
                (request.epoch, -2, (shapes, np.stack(poses), seconds_per_frame), request.update, request.env_steps)
            )
            poses = []
            for frame, state in enumerate(states):
                probe.restore(state)
                send(frame, camera.render())
        else:  # no recorded states: act with the policy's mean in this process's env
            policy.load_state_dict(
                {name: torch.from_numpy(np.array(value)) for name, value in request.policy_state.items()}
            )
            with quiet_native_output():
                observation, _ = env.reset(seed=request.epoch)
            for frame in range(frames):
                if probe is not None:
                    poses.append(probe.body_poses())
                send(frame, camera.render())
                observation, _, terminated, truncated, _ = env.step(policy.act(observation[None])[0])
                if terminated or truncated:
                    break
        clip_poses = np.stack(poses) if poses else None
        frames_out.put((request.epoch, -1, (shapes, clip_poses, seconds_per_frame), request.update, request.env_steps))
    env.close()


class RobotRenderer(BaseObserver):
    """Asks a render process for a clip every ``every_epochs`` epochs and hands frames to ``sink``."""

    def __init__(
        self,
        sink: FrameSink,
        *,
        every_epochs: int = 10,
        frames: int = 100,
        width: int = 240,
        height: int = 180,
        pose_sinks: Sequence[PoseSink] = (),
        on_lost: Callable[[str], None] | None = None,
        end_wait_secs: float = 3.0,
    ) -> None:
        self.sink = sink
        self.on_lost = on_lost
        """Told once, with a sentence saying what happened, when the render process dies."""
        self.on_cut: Callable[[str], None] | None = None
        """Told, with a sentence, when the run ended before its last clip was rendered whole."""
        self.end_wait_secs = end_wait_secs
        self.lost = False
        self._lost_lock = threading.Lock()
        self.pose_sinks = list(pose_sinks)
        self.clips_from_states = 0
        self.every_epochs = every_epochs
        self.frames = frames
        self.width, self.height = width, height
        self.clips_requested = 0
        self.clips_skipped = 0
        self.frames_logged = 0
        self._clip: tuple[int, int] | None = None
        """(epoch, frames received) of the clip asked for last."""
        self._busy = threading.Event()
        self._ending = threading.Event()
        """Set by :meth:`on_run_end` before it may kill the render process: that end is not a loss."""
        self._process: mp.process.BaseProcess | None = None
        self._requests: mp.Queue | None = None
        self._frames: mp.Queue | None = None
        self._reader: threading.Thread | None = None

    def on_run_start(self, info: RunInfo) -> None:
        context = mp.get_context("spawn")
        # Room for one request and the end (None): a clip is asked for only when none is in progress.
        self._requests, self._frames = context.Queue(maxsize=2), context.Queue(maxsize=4 * self.frames)
        # At exit, never wait to flush a queue the render process may no longer read (a killed
        # renderer would otherwise keep the trainer from exiting).
        self._requests.cancel_join_thread()
        self._frames.cancel_join_thread()
        from ppg_core.config import TrainConfig

        # The run's network, as its config names it (plain values: they cross to a spawned process).
        policy_spec = TrainConfig.from_dict(info.config).policy_spec.as_dict()
        self._process = context.Process(
            target=_render_worker,
            args=(
                self._requests,
                self._frames,
                info.env_id,
                policy_spec,
                info.obs_dim,
                info.act_dim,
                self.frames,
                self.width,
                self.height,
                int(info.config["max_episode_steps"]),
            ),
            daemon=True,
            name="ppg-viz-robot-renderer",
        )
        self._process.start()
        self._reader = threading.Thread(target=self._read_frames, daemon=True, name="robot-frames")
        self._reader.start()

    def _read_frames(self) -> None:
        assert self._frames is not None
        while True:
            try:
                item = self._frames.get(timeout=0.5)
            except queue.Empty:
                if self._process is None:
                    return
                if not self._process.is_alive():
                    if not self._ending.is_set():  # else the run's end stopped it, and says so itself
                        self._report_lost(self._process)
                    return
                continue
            except (EOFError, OSError):
                return
            if item is None:
                return
            epoch, frame, png, update, env_steps = item
            if frame == -2 or (frame == -1 and png[1] is not None):  # a clip's shapes and body poses
                shapes, poses, seconds_per_frame = png
                for pose_sink in self.pose_sinks:
                    pose_sink(shapes, epoch, poses, seconds_per_frame)
            if frame == -1:  # clip done
                self._busy.clear()
            if frame < 0:
                continue
            self.sink(epoch, frame, png, update, env_steps)
            self.frames_logged += 1
            self._clip = (epoch, frame + 1)

    def _report_lost(self, process: mp.process.BaseProcess) -> None:
        from ppg_core.vector_env import exit_description

        with self._lost_lock:  # the reader and the run's end may both find it dead: say it once
            if self.lost:
                return
            self.lost = True
        self._busy.clear()
        if self.on_lost is not None:
            self.on_lost(
                f"robot view lost: the render process (pid {process.pid}) {exit_description(process.exitcode)}; "
                "training goes on without robot clips (run.rrd keeps the frames rendered so far)"
            )

    def on_epoch(self, record: EpochRecord) -> None:
        if record.epoch % self.every_epochs != 0 or self._requests is None or self.lost:
            return
        if self._busy.is_set():
            self.clips_skipped += 1  # the last clip is still rendering: skip, never queue
            return
        self._busy.set()
        self._clip = (record.epoch, 0)
        self.clips_requested += 1
        states = record.simulator_states
        if states is not None:
            self.clips_from_states += 1
        self._requests.put(
            ClipRequest(record.epoch, record.last_update, record.env_steps, dict(record.policy_state), states)
        )

    def wait_idle(self, timeout_secs: float) -> bool:
        """Wait for the clip in progress (tests use it; a real run never waits)."""
        deadline = time.monotonic() + timeout_secs
        while self._busy.is_set() and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self._busy.is_set()

    def on_run_end(self) -> None:
        self._ending.set()
        if self._requests is not None:
            with contextlib.suppress(Exception):
                self._requests.put(None, timeout=1)
        cut = False
        if self._process is not None:
            self._process.join(timeout=self.end_wait_secs)
            if self._process.is_alive():
                cut = self._busy.is_set()  # else it was only slow to exit
                self._process.kill()
                self._process.join(timeout=5)
            elif self._process.exitcode != 0:  # it died before it was told to stop: in the last epoch
                self._report_lost(self._process)
        if self._frames is not None:
            with contextlib.suppress(Exception):
                self._frames.put(None, timeout=1)
        if self._reader is not None:
            self._reader.join(timeout=5)  # takes the frames already sent
        self._process = None
        if cut and self._clip is not None and self.on_cut is not None:
            epoch, received = self._clip
            self.on_cut(
                f"the robot clip of epoch {epoch} was cut at the run's end: {received} of its {self.frames} "
                f"frames were rendered within {self.end_wait_secs:g} s (run.rrd keeps them)"
            )
