"""A vector of envs stepped in worker processes, with gymnasium's same-step autoreset.

Actions are passed to the envs exactly as sampled (see :mod:`ppg_core.envs`).

What crosses the pipe, and the worker processes' loop, are in :mod:`ppg_core.env_worker`:
a step goes as raw bytes, not pickled, since pickling a step's six small arrays both ways
cost the trainer more CPU than the rest of its roll-out loop, and on a machine with as many
cores as workers every microsecond of it is taken from the workers' stepping
(docs/benchmarks.md).
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import selectors
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler

import numpy as np

from ppg_core.env_worker import (
    STEP_TAG,
    STEPPED_TAG,
    EnvGroup,
    EnvReplay,
    EnvWorkerDied,
    Payload,
    VectorStep,
    exit_description,
    interrupts_held,
    worker_main,
)

__all__ = ["EnvReplay", "EnvWorkerDied", "VectorEnv", "VectorStep", "exit_description"]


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
        self._local: EnvGroup | None = None
        self._local_pending = np.empty(0)
        self._ready: list[int] = []
        self._selector: selectors.BaseSelector | None = None
        self._replays: list[EnvReplay] | None = None
        self.not_restored: list[int] = []
        if self.num_envs == 1 or workers <= 1:
            self._local = EnvGroup(env_id, max_episode_steps, seeds, replays)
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
                    target=worker_main,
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
                with interrupts_held():  # an interrupt comes once the worker is in the lists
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

    def _receive(self, worker: int, kind: type[Payload]) -> Payload:
        """Worker ``worker``'s answer: ``kind`` is what the command sent to it gives (the first
        observations after starting, a :class:`VectorStep` after a step)."""
        try:
            data = self._connections[worker].recv_bytes()
        except (EOFError, ConnectionResetError) as error:
            raise self._died(worker) from error
        if data[: len(STEPPED_TAG)] == STEPPED_TAG and kind is VectorStep:
            part = self._slices[worker]
            step = VectorStep.unpacked(data, len(STEPPED_TAG), part.stop - part.start, self.first_observations[0])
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
                connection.send_bytes(STEP_TAG + np.ascontiguousarray(actions).tobytes())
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
                while connection.recv_bytes()[: len(STEPPED_TAG)] == STEPPED_TAG:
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
