"""A vector of envs stepped in worker processes, with gymnasium's same-step autoreset.

Actions are passed to the envs exactly as sampled (see :mod:`ppg_core.envs`).

A step goes over the pipe as raw bytes, not pickled: the float32 actions one way, one float64
buffer of the step's values back (:meth:`VectorStep.packed`). Every value is a float32,
float64 or bool, which float64 holds exactly, so the envs and the roll-out see what they
would in-process. Pickling a step's six small arrays both ways cost the trainer more CPU
than the rest of its roll-out loop, and on a machine with as many cores as workers every
microsecond of it is taken from the workers' stepping (docs/benchmarks.md). Other commands
(replays, close) are pickled as usual: a pickle starts with byte 0x80, a step's tag does not.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import multiprocessing as mp
import selectors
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

_Payload = TypeVar("_Payload")

_STEP = b"ppg-step"
"""Tags a step command: the float32 actions' bytes follow (8 bytes, so they stay aligned)."""
_STEPPED = b"ppg-done"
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


class _ReplayableEnv:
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


class _EnvGroup:
    """Envs stepped one after the other in the current process; the body of every worker."""

    def __init__(
        self, env_id: str, max_episode_steps: int, seeds: list[int], replays: list[EnvReplay] | None = None
    ) -> None:
        self.envs = [
            _ReplayableEnv(env_id, max_episode_steps, seed, None if replays is None else replays[index])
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


def _worker(
    connection: Connection, env_id: str, max_episode_steps: int, seeds: list[int], replays: list[EnvReplay] | None
) -> None:
    try:
        group = _EnvGroup(env_id, max_episode_steps, seeds, replays)
        connection.send(("ready", group.first_observations))
        size = len(group.envs)
        while True:
            message = connection.recv_bytes()
            if message[: len(_STEP)] == _STEP:
                actions = np.frombuffer(message, dtype=np.float32, offset=len(_STEP)).reshape(size, -1).copy()
                connection.send_bytes(_STEPPED + group.step(actions).packed())
                continue
            command, payload = ForkingPickler.loads(message)
            if command == "step":  # actions of another dtype than float32, pickled as they are
                connection.send_bytes(_STEPPED + group.step(payload).packed())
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
def _interrupts_held() -> Iterator[None]:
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
    previous = {number: signal.signal(number, lambda got, _frame: held.append(got)) for number in _INTERRUPTS}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for got in held:
            signal.raise_signal(got)  # to the handler it was meant for (KeyboardInterrupt, most often)


_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


class VectorEnv:
    """``E`` copies of an env, spread over ``W = min(E, workers)`` processes (or in-process for E = 1).

    Each env is seeded with its own seed (``seeds[i]``), so a run is reproducible for a
    given seed and number of envs. Episodes that end are reset at once and their final
    observation is handed back for bootstrapping (gymnasium's "same-step" autoreset).

    With ``replays`` (from :meth:`replays` of an earlier vector, say before a kill), every
    env is brought back to where that one stood; :attr:`first_observations` is then where
    they came back to, and :attr:`not_restored` lists the envs whose observation differs
    from the one saved in their replay (an env whose dynamics are not deterministic).

    With ``wait=False`` it only starts the workers and returns: call :meth:`wait_until_ready`
    before using it.
    """

    def __init__(
        self,
        env_id: str,
        max_episode_steps: int,
        seeds: list[int],
        *,
        workers: int,
        replays: list[EnvReplay] | None = None,
        wait: bool = True,
    ) -> None:
        if replays is not None and len(replays) != len(seeds):
            raise ValueError(f"{len(replays)} env replays for {len(seeds)} envs")
        self.num_envs = len(seeds)
        self.env_id = env_id
        self._connections: list[Connection] = []
        self._processes: list[mp.process.BaseProcess] = []
        self._slices: list[slice] = []
        self._local: _EnvGroup | None = None
        self._local_pending = np.empty(0)
        self._ready: list[int] = []
        self._selector: selectors.BaseSelector | None = None
        self._replays: list[EnvReplay] | None = None
        self.not_restored: list[int] = []
        if self.num_envs == 1 or workers <= 1:
            self._local = _EnvGroup(env_id, max_episode_steps, seeds, replays)
            self.first_observations = self._local.first_observations
            self._check_restored(replays)
            return
        workers = min(workers, self.num_envs)
        context = mp.get_context("spawn")  # fork after torch and pybullet have started is unsafe
        bounds = np.linspace(0, self.num_envs, workers + 1).round().astype(int)
        try:
            for start, stop in itertools.pairwise(bounds):
                parent, child = context.Pipe()
                process = context.Process(
                    target=_worker,
                    args=(
                        child,
                        env_id,
                        max_episode_steps,
                        seeds[start:stop],
                        None if replays is None else replays[start:stop],
                    ),
                    daemon=True,
                )
                self._connections.append(parent)
                with _interrupts_held():  # an interrupt comes once the worker is in the lists
                    try:
                        process.start()
                    finally:
                        child.close()
                    self._processes.append(process)
                    self._slices.append(slice(int(start), int(stop)))
        except BaseException:
            # No caller gets a vector to close, and a process that outlives this one (a reused
            # Ray worker trains run after run) would keep the workers already started.
            self._end_workers()
            raise
        self._replays = replays
        if wait:
            self.wait_until_ready()

    def wait_until_ready(self) -> None:
        """Wait until every worker has made its envs (:attr:`first_observations` is then set).

        A vector made with ``wait=False`` has only started its workers: they make their envs
        while the caller does other work (the trainer builds its networks meanwhile), and this
        must be called before anything else. Raises :class:`EnvWorkerDied` for a worker that
        died starting; the workers are ended then.
        """
        if self._selector is not None or self._local is not None:
            return
        try:
            firsts = [self._receive(worker, np.ndarray) for worker in range(len(self._connections))]
        except BaseException:
            self._end_workers()
            raise
        self.first_observations = np.concatenate(firsts)
        self._check_restored(self._replays)
        # Registered once: multiprocessing's wait() builds and fills a selector on every call.
        self._selector = selectors.DefaultSelector()
        for index, connection in enumerate(self._connections):
            self._selector.register(connection, selectors.EVENT_READ, index)

    def _end_workers(self) -> None:
        """Terminate and join every worker started so far, and close their pipes."""
        for process in self._processes:
            if process.is_alive():
                process.terminate()
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():  # SIGTERM ignored or stuck in native code
                process.kill()
                process.join(timeout=5)
        for connection in self._connections:
            connection.close()
        self._connections.clear()
        self._processes.clear()
        self._close_selector()

    def _close_selector(self) -> None:
        if self._selector is not None:
            self._selector.close()
            self._selector = None

    def _check_restored(self, replays: list[EnvReplay] | None) -> None:
        if replays is not None:
            self.not_restored = [
                index
                for index, replay in enumerate(replays)
                if not np.array_equal(self.first_observations[index], replay.observation)
            ]

    def _receive(self, worker: int, kind: type[_Payload]) -> _Payload:
        """Worker ``worker``'s answer: ``kind`` is what the command sent to it gives (the first
        observations after starting, a :class:`VectorStep` after a step)."""
        try:
            data = self._connections[worker].recv_bytes()
        except (EOFError, ConnectionResetError) as error:
            raise self._died(worker) from error
        if data[: len(_STEPPED)] == _STEPPED and kind is VectorStep:
            part = self._slices[worker]
            step = VectorStep.unpacked(data, len(_STEPPED), part.stop - part.start, self.first_observations[0])
            return step  # type: ignore[return-value]
        status, payload = ForkingPickler.loads(data)
        if status == "error":
            raise EnvWorkerDied(worker, f"env worker {worker} ({self.env_id}) failed: {payload}")
        if not isinstance(payload, kind):
            raise RuntimeError(f"an env worker answered with a {type(payload).__name__}, not a {kind.__name__}")
        return payload

    @property
    def groups(self) -> list[slice]:
        """The envs each worker steps together (one group in-process)."""
        return self._slices if self._local is None else [slice(0, self.num_envs)]

    def record_states(self, steps: int) -> None:
        """Make env 0 capture its simulator state after each of its next ``steps`` steps; the
        states come back in :attr:`VectorStep.simulator_state` of group 0. Envs without a
        probe (:func:`ppg_core.sim.probe_for`) record nothing."""
        if self._local is not None:
            self._local.record_states(steps)
            return
        try:
            self._connections[0].send(("record", steps))
        except (BrokenPipeError, ConnectionResetError) as error:
            raise self._died(0) from error

    def replays(self) -> list[EnvReplay]:
        """What brings every env back to where it stands now (between two steps), in env order."""
        if self._local is not None:
            return self._local.replays()
        replays: list[EnvReplay] = []
        for worker, connection in enumerate(self._connections):
            try:
                connection.send(("replays", None))
            except (BrokenPipeError, ConnectionResetError) as error:
                raise self._died(worker) from error
            replays += self._receive(worker, list)
        return replays

    def send(self, group: int, actions: np.ndarray) -> None:
        """Start stepping one group's envs with ``actions [group size, act_dim]``."""
        if self._local is not None:
            self._local_pending = actions
            return
        connection = self._connections[group]
        try:
            if actions.dtype == np.float32:  # what the roll-out samples: as raw bytes
                connection.send_bytes(_STEP + np.ascontiguousarray(actions).tobytes())
            else:
                connection.send(("step", actions))
        except (BrokenPipeError, ConnectionResetError) as error:
            raise self._died(group) from error

    def _died(self, worker: int) -> EnvWorkerDied:
        """What to raise when worker ``worker``'s pipe broke: it has ended, or ends at once."""
        process = self._processes[worker]
        process.join(timeout=2)
        envs = self._slices[worker]
        which = f"env {envs.start}" if envs.stop - envs.start == 1 else f"envs {envs.start}-{envs.stop - 1}"
        return EnvWorkerDied(
            worker,
            f"env worker {worker} (pid {process.pid}, {self.env_id}, {which}) died "
            f"({exit_description(process.exitcode)})",
        )

    def receive(self) -> tuple[int, VectorStep]:
        """Wait for any group whose step is done: ``(group, its step)``.

        Groups are handled as soon as each is ready, so no worker waits for another.
        """
        if self._local is not None:
            return 0, self._local.step(self._local_pending)
        assert self._selector is not None
        if not self._ready:
            self._ready = [key.data for key, _ in self._selector.select()]
        group = self._ready.pop()
        return group, self._receive(group, VectorStep)

    def step(self, actions: np.ndarray) -> VectorStep:
        """Step every env with its row of ``actions [E, act_dim]`` and wait for all."""
        groups = self.groups
        for index, part in enumerate(groups):
            self.send(index, actions[part])
        results: dict[int, VectorStep] = dict(self.receive() for _ in groups)
        return VectorStep.concatenate([results[index] for index in range(len(groups))])

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
            return
        for connection in self._connections:
            try:
                connection.send(("close", None))
                while connection.recv_bytes()[: len(_STEPPED)] == _STEPPED:
                    pass  # a step nobody read: the roll-out stopped at another worker's death
            except (OSError, EOFError):
                pass
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.kill()
        self._connections.clear()
        self._processes.clear()
        self._close_selector()

    def __enter__(self) -> VectorEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
