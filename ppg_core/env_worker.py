"""The worker side of :class:`ppg_core.vector_env.VectorEnv`: what crosses the pipe, the envs a
worker process steps, and its loop.

A step goes over the pipe as raw bytes, not pickled: the float32 actions one way, one float64
buffer of the step's values back (:meth:`VectorStep.packed`). Every value is a float32,
float64 or bool, which float64 holds exactly, so the envs and the roll-out see what they
would in-process (tests/test_trainer.py compares the two). Other commands (replays, close)
are pickled as usual: a pickle starts with byte 0x80, a step's tag does not.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import TypeVar

import numpy as np

from ppg_core.envs import make_env, quiet_native_output
from ppg_core.sim import SimulatorProbe, probe_for

Payload = TypeVar("Payload")

STEP_TAG = b"ppg-step"
"""Tags a step command: the float32 actions' bytes follow (8 bytes, so they stay aligned)."""
STEPPED_TAG = b"ppg-done"
"""Tags a step's answer: :meth:`VectorStep.packed`'s bytes follow."""


class EnvWorkerDied(RuntimeError):
    """An env worker process ended (killed, or crashed in native code) or its env raised;
    the message names the worker, its env and its envs, and how it ended."""

    def __init__(self, worker: int, message: str) -> None:
        super().__init__(message)
        self.worker = worker


def exit_description(exitcode: int | None) -> str:
    """How a process ended, from :attr:`multiprocessing.Process.exitcode` (negative: a signal)."""
    if exitcode is None:
        return "closed its pipe"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


@dataclass(frozen=True)
class VectorStep:
    """What one step of ``E`` envs returns. Envs that ended are reset already."""

    observations: np.ndarray
    """``[E, obs_dim]`` the next observations (after a reset where an episode ended)."""
    rewards: np.ndarray
    """``[E]``"""
    terminated: np.ndarray
    """``[E]`` bool: a true end (no bootstrap)."""
    truncated: np.ndarray
    """``[E]`` bool: the time limit (bootstrap with V of the final observation)."""
    final_observations: np.ndarray
    """``[E, obs_dim]`` the last observation of the episodes that ended (rows of other envs are 0)."""
    simulator_state: np.ndarray | None = None
    """``[state_size]`` env 0's simulator state after this step (before any reset), while
    :meth:`VectorEnv.record_states` asks for it; None otherwise."""

    def packed(self) -> bytes:
        """Every value as float64, in one buffer: observations, final observations, rewards,
        terminated, truncated, then the simulator state if there is one."""
        parts = [self.observations.ravel(), self.final_observations.ravel(), self.rewards, self.terminated, self.truncated]
        if self.simulator_state is not None:
            parts.append(self.simulator_state)
        return np.concatenate(parts, dtype=np.float64).tobytes()

    @staticmethod
    def unpacked(data: bytes, offset: int, envs: int, observation: np.ndarray) -> VectorStep:
        """The step :meth:`packed` wrote at ``offset`` of ``data``, for ``envs`` envs whose
        observations have ``observation``'s shape and dtype."""
        values = np.frombuffer(data, dtype=np.float64, offset=offset)
        size = envs * observation.size
        shape = (envs, *observation.shape)
        rewards, terminated, truncated = values[2 * size : 2 * size + 3 * envs].reshape(3, envs)
        state = values[2 * size + 3 * envs :]
        return VectorStep(
            observations=values[:size].reshape(shape).astype(observation.dtype),
            rewards=rewards.copy(),
            terminated=terminated != 0,
            truncated=truncated != 0,
            final_observations=values[size : 2 * size].reshape(shape).astype(observation.dtype),
            simulator_state=state.copy() if state.size else None,
        )

    @staticmethod
    def concatenate(parts: list[VectorStep]) -> VectorStep:
        """One step of all envs from the steps of its groups, in env order; the simulator
        state is group 0's (env 0 is the one that records)."""
        return VectorStep(
            observations=np.concatenate([part.observations for part in parts]),
            rewards=np.concatenate([part.rewards for part in parts]),
            terminated=np.concatenate([part.terminated for part in parts]),
            truncated=np.concatenate([part.truncated for part in parts]),
            final_observations=np.concatenate([part.final_observations for part in parts]),
            simulator_state=parts[0].simulator_state,
        )


@dataclass(frozen=True)
class EnvReplay:
    """What brings one env back to where it stands, in a new process (an exact resume).

    An env's state is a function of its seed, the random state its current episode's reset
    drew from, and the actions since: re-creating it, resetting from that random state and
    stepping those actions gives it back bit for bit, for any env whose dynamics are
    deterministic (the Bullet and MuJoCo envs are; :class:`VectorEnv` checks it by the
    observation). No simulator-specific state has to be saved.
    """

    seed: int
    """The seed of the env's first reset."""
    reset_random_state: str
    """JSON of ``env.unwrapped.np_random``'s bit-generator state just before the current
    episode's reset; empty while the env is in its first episode (reset with ``seed``)."""
    actions: np.ndarray
    """``[steps, act_dim]`` the current episode's actions so far, as the env received them."""
    observation: np.ndarray
    """``[obs_dim]`` where the env stands (its observation, at full precision): a replay
    that does not come back to it was not exact."""


class ReplayableEnv:
    """One env that keeps what :class:`EnvReplay` needs as it steps (same-step autoreset)."""

    def __init__(self, env_id: str, max_episode_steps: int, seed: int, replay: EnvReplay | None) -> None:
        self.env = make_env(env_id, max_episode_steps)
        self.seed = seed
        with quiet_native_output():  # pybullet connects (and prints) on the first reset
            self.observation: np.ndarray = self.env.reset(seed=seed)[0]
        self.env.action_space.seed(seed)
        self.reset_random_state = ""
        self.actions: list[np.ndarray] = []
        if replay is not None:
            self._replay(replay)

    def _replay(self, replay: EnvReplay) -> None:
        if replay.reset_random_state:
            self._reset(json.loads(replay.reset_random_state))
        for action in replay.actions:
            if self.step(action)[4] is not None:  # it ended where the original did not: not deterministic
                return

    def _reset(self, random_state: dict[str, object] | None = None) -> None:
        # Set in place: the Bullet envs' robots share this Generator object with the env.
        generator = self.env.unwrapped.np_random
        if random_state is not None:
            generator.bit_generator.state = random_state
        self.reset_random_state = json.dumps(generator.bit_generator.state)
        self.actions = []
        self.observation = self.env.reset()[0]

    def step(
        self, action: np.ndarray, probe: SimulatorProbe | None = None
    ) -> tuple[np.ndarray, float, bool, bool, np.ndarray | None, np.ndarray | None]:
        """``(next observation, reward, terminated, truncated, final observation or None,
        simulator state or None)``; an episode that ends is reset at once."""
        observation, reward, terminated, truncated, _ = self.env.step(action)
        self.actions.append(np.array(action, copy=True))
        state = probe.capture() if probe is not None else None  # the moment the step ended, before a reset
        final = None
        self.observation = observation
        if terminated or truncated:
            final = observation
            self._reset()
        return self.observation, float(reward), bool(terminated), bool(truncated), final, state

    def replay_state(self) -> EnvReplay:
        empty = np.zeros((0, *(self.env.action_space.shape or ())), dtype=np.float32)
        actions = np.stack(self.actions) if self.actions else empty
        return EnvReplay(self.seed, self.reset_random_state, actions, np.array(self.observation, copy=True))


class EnvGroup:
    """Envs stepped one after the other in the current process; the body of every worker."""

    def __init__(
        self, env_id: str, max_episode_steps: int, seeds: list[int], replays: list[EnvReplay] | None = None
    ) -> None:
        self.envs = [
            ReplayableEnv(env_id, max_episode_steps, seed, None if replays is None else replays[index])
            for index, seed in enumerate(seeds)
        ]
        self.first_observations = np.stack([env.observation for env in self.envs])
        self._probe: SimulatorProbe | None = None
        self._probe_checked = False
        self._record_steps_left = 0

    def record_states(self, steps: int) -> None:
        """Capture the first env's simulator state after each of the next ``steps`` steps."""
        if not self._probe_checked:
            self._probe, self._probe_checked = probe_for(self.envs[0].env), True
        self._record_steps_left = steps if self._probe is not None else 0

    def replays(self) -> list[EnvReplay]:
        return [env.replay_state() for env in self.envs]

    def step(self, actions: np.ndarray) -> VectorStep:
        count = len(self.envs)
        observations = np.empty_like(self.first_observations)
        finals = np.zeros_like(self.first_observations)
        rewards = np.empty(count)
        terminated = np.zeros(count, dtype=bool)
        truncated = np.zeros(count, dtype=bool)
        recording = self._record_steps_left > 0
        state = None
        for index, env in enumerate(self.envs):
            probe = self._probe if recording and index == 0 else None
            observation, rewards[index], terminated[index], truncated[index], final, captured = env.step(
                actions[index], probe
            )
            observations[index] = observation
            if final is not None:
                finals[index] = final
            if captured is not None:
                state = captured
        if recording:
            self._record_steps_left -= 1
        return VectorStep(observations, rewards, terminated, truncated, finals, state)

    def close(self) -> None:
        for env in self.envs:
            env.env.close()


def worker_main(
    connection: Connection, env_id: str, max_episode_steps: int, seeds: list[int], replays: list[EnvReplay] | None
) -> None:
    try:
        group = EnvGroup(env_id, max_episode_steps, seeds, replays)
        connection.send(("ready", group.first_observations))
        size = len(group.envs)
        while True:
            message = connection.recv_bytes()
            if message[: len(STEP_TAG)] == STEP_TAG:
                actions = np.frombuffer(message, dtype=np.float32, offset=len(STEP_TAG)).reshape(size, -1).copy()
                connection.send_bytes(STEPPED_TAG + group.step(actions).packed())
                continue
            command, payload = ForkingPickler.loads(message)
            if command == "step":  # actions of another dtype than float32, pickled as they are
                connection.send_bytes(STEPPED_TAG + group.step(payload).packed())
            elif command == "replays":
                connection.send(("ok", group.replays()))
            elif command == "record":  # no answer: the next step's answers carry the states
                group.record_states(payload)
            elif command == "close":
                group.close()
                connection.send(("ok", None))
                return
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        return
    except Exception as error:  # report the env's failure to the trainer instead of hanging it
        connection.send(("error", f"{type(error).__name__}: {error}"))


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM back until the block is done, then deliver them as they came.

    Around starting a worker: an interrupt that lands inside :meth:`multiprocessing.Process.start`
    leaves a child whose pid is lost, and whose start-up data was cut off, so it prints a
    traceback of its own. Held, the interrupt comes once the worker is one this vector can end.
    Python runs signal handlers in the main thread only, so elsewhere nothing is held.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = {number: signal.signal(number, lambda got, _frame: held.append(got)) for number in INTERRUPTS}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for got in held:
            signal.raise_signal(got)  # to the handler it was meant for (KeyboardInterrupt, most often)


INTERRUPTS = (signal.SIGINT, signal.SIGTERM)
