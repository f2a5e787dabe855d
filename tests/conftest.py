from __future__ import annotations

import contextlib
import socket
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo


@dataclass
class Recorder(BaseObserver):
    """Keeps every record it is given."""

    infos: list[RunInfo] = field(default_factory=list)
    iterations: list[IterationRecord] = field(default_factory=list)
    epochs: list[EpochRecord] = field(default_factory=list)
    events: list[EventRecord] = field(default_factory=list)
    ended: int = 0

    def on_run_start(self, info: RunInfo) -> None:
        self.infos.append(info)

    def on_iteration(self, record: IterationRecord) -> None:
        self.iterations.append(record)

    def on_epoch(self, record: EpochRecord) -> None:
        self.epochs.append(record)

    def on_event(self, record: EventRecord) -> None:
        self.events.append(record)

    def on_run_end(self) -> None:
        self.ended += 1


class BrokenAfter(gym.Env):
    """A tiny real env that turns an observation (or the reward) non-finite after some steps."""

    def __init__(self, after: int = 150, what: str = "observation") -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.after, self.what, self.steps = after, what, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.standard_normal(3).astype(np.float32), {}

    def step(self, action):
        self.steps += 1
        observation = self.np_random.standard_normal(3).astype(np.float32)
        reward = float(-np.square(action).sum())
        if self.steps > self.after:
            if self.what == "observation":
                observation[0] = np.nan
            else:
                reward = float("inf")
        return observation, reward, False, False, {}


class Unseeded(BrokenAfter):
    """A tiny real env whose steps draw from the operating system's entropy, not its seed:
    replaying its actions cannot bring it back, so it resumes inexactly."""

    def step(self, action):
        observation, reward, terminated, truncated, info = super().step(action)
        return (
            observation + np.random.default_rng().standard_normal(3).astype(np.float32),
            reward,
            terminated,
            truncated,
            info,
        )


gym.register("TestUnseeded-v0", entry_point=Unseeded, kwargs={"after": 10**9})
gym.register("TestBrokenObservation-v0", entry_point=BrokenAfter, kwargs={"what": "observation"})
gym.register("TestBrokenReward-v0", entry_point=BrokenAfter, kwargs={"what": "reward"})


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


def free_ports(count: int = 1) -> list[int]:
    """``count`` different ports nothing listens on at 127.0.0.1 now, picked by the OS (bind to
    port 0): a test never takes a fixed port another program or test may hold. All are bound at
    once, so no two are the same."""
    with contextlib.ExitStack() as stack:
        probes = [stack.enter_context(socket.socket()) for _ in range(count)]
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]


def free_port() -> int:
    """One port nothing listens on at 127.0.0.1 now (see :func:`free_ports`)."""
    return free_ports(1)[0]


def port_flags(*flags: str) -> list[str]:
    """Each flag followed by a port free now: ``port_flags("--port", "--web-port")`` gives
    ``["--port", "41233", "--web-port", "40117"]``."""
    return [item for flag, port in zip(flags, free_ports(len(flags)), strict=True) for item in (flag, str(port))]


def save_what_the_server_holds(grpc_url: str, save_to: Path) -> subprocess.Popen[bytes]:
    """A real client of a rerun server, ``rerun --save FILE URL``, that writes to ``save_to``
    what the server sends a newly connected viewer, as it arrives; kill its process group when
    done. rerun opens a gRPC server of its own too, on 0.0.0.0:9876 unless told otherwise, and
    saves nothing when that port is taken (a CI machine's other rerun, seen): so it gets a free
    port on 127.0.0.1."""
    from ppg_viz.rerun.viewer import rerun_executable

    return subprocess.Popen(
        [rerun_executable(), "--save", str(save_to), *port_flags("--port"), "--bind", "127.0.0.1", grpc_url],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def child_pids(pid: int) -> list[int]:
    """The processes ``pid`` started, from every one of its threads (Linux:
    /proc/<pid>/task/*/children; a thread's fork is listed under it). A thread that ends
    between the listing and the read is skipped (seen in CI: a trainer's threads come and go)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(child) for child in (task / "children").read_text().split()]
        except FileNotFoundError:
            continue
    return found
