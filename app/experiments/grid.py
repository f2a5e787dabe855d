"""Running a grid on Ray: one ordinary, headless training run per (env, algo, seed) as a Ray task.

Ray schedules the tasks (locally after ``ray.init()``, or on a cluster); this module only
submits them, watches their run folders for the progress line, and keeps the manifest
(:mod:`ppg_viz.experiments.manifest`):

- A finished run is never run again. Every other run is submitted; inside its task, a run
  folder with ``checkpoints/last.pt`` resumes from it (the Trainer's resume), and a folder
  cut before its first checkpoint starts anew.
- A run that fails (its task raises, or its worker process dies) is submitted once more, with a
  ``retry`` line in grid.log; the retry resumes from the checkpoint. A second failure is recorded
  in the manifest with its error, and the report leaves the run out with a note. Ray's own retries
  are off, so every attempt is one the driver made and logged.
- The driver also feeds the grid's live view and ``GRID_DIR/grid.rrd`` (:mod:`ppg_viz.experiments.grid_live`)
  at every look at the run folders: it reads what the runs wrote there (progress.csv, and the
  ``plane_latest.npz`` each task writes once per epoch), so no run sends anything over the network.
- Ctrl-C (or SIGTERM) cancels every task: Ray raises KeyboardInterrupt inside each, the
  Trainer closes its envs and recorder, and ``last.pt`` keeps the last whole epoch, so the
  same command resumes the grid. A SIGKILL of the driver loses at most each run's epoch in flight.
"""

from __future__ import annotations

import csv
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol

import ray

from .manifest import GridInputError, Manifest, RunKey

PROGRESS_SECS = 2.0
"""How often the progress line is redrawn (and the run folders read)."""
ADDRESS_TIMEOUT_SECS = 30.0
CANCEL_WAIT_SECS = 30.0
TASK_MARKER = "grid_task.txt"
"""Written by a run's task when it starts: the token of the grid invocation that submitted it, then
the task's process id (one per line)."""
ATTEMPTS = 2
"""A run's first try and its one retry."""


class RunFailed(RuntimeError):
    """A run ended without finishing (NaN guard): the message is the Trainer's reason."""


def train_run(config_data: dict[str, Any], token: str) -> dict[str, Any]:
    """One headless training run in its folder (the Ray task's body); returns ``{"epochs_done": n}``."""
    from ppg_core.config import TrainConfig
    from ppg_core.records import QueuedObserver
    from ppg_core.trainer import Trainer

    from ..rerun.recorder import RerunRecorder
    from .grid_plane import PlaneFileWriter

    config = TrainConfig.from_dict(config_data)
    assert config.out is not None
    run_dir = config.out
    resume = (run_dir / "checkpoints" / "last.pt").is_file()
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)  # cut before its first epoch: nothing to keep
    trainer = Trainer(
        config,
        run_dir=run_dir,
        # The plane file is what the grid's live view shows of the run (ppg_viz.experiments.grid_live).
        observers=[QueuedObserver(RerunRecorder(run_dir / "run.rrd")), QueuedObserver(PlaneFileWriter(run_dir))],
        resume=resume,
    )
    (run_dir / TASK_MARKER).write_text(f"{token}\n{os.getpid()}\n")
    result = trainer.run()
    if result.status != "finished":
        raise RunFailed(f"{result.status} at epoch {result.epochs_done}: {result.reason}")
    return {"epochs_done": result.epochs_done}


def env_steps_done(run_dir: Path) -> int:
    """TotalEnvInteracts of the run's last finished epoch (0 before the first, or when the folder
    cannot be read: the run's own task then fails and reports why)."""
    try:
        with open(run_dir / "progress.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError:
        return 0
    return int(rows[-1]["TotalEnvInteracts"]) if rows else 0


def check_address(address: str) -> None:
    """:class:`GridInputError` unless a Ray head answers at HOST:PORT within 30 s.

    A TCP connection is not enough (a proxy or another server may accept it, and Ray's own
    client then retries for minutes): a child process asks the head's GCS for a key with
    Ray's own client, under this process's environment (RAY_AUTH_MODE, RAY_AUTH_TOKEN), and is
    killed at the deadline.
    """
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit():
        raise GridInputError(f"--address {address!r} is malformed: give HOST:PORT of a Ray head, e.g. 10.0.0.5:6379")
    deadline = time.monotonic() + ADDRESS_TIMEOUT_SECS
    not_a_head = f"--address {address}: no Ray head answers there"
    start_one = f"start one with `ray start --head --port {port}`"
    try:
        with socket.create_connection((host, int(port)), timeout=ADDRESS_TIMEOUT_SECS):
            pass
    except OSError as error:
        raise GridInputError(f"{not_a_head} ({error.strerror or error}); {start_one}") from None
    try:
        probe = subprocess.run(
            [sys.executable, "-c", GCS_PROBE, address],
            capture_output=True,
            text=True,
            timeout=max(1.0, deadline - time.monotonic()),
        )
    except subprocess.TimeoutExpired:
        raise GridInputError(
            f"{not_a_head} (something accepts connections but gave no Ray answer within {ADDRESS_TIMEOUT_SECS:.0f} s); {start_one}"
        ) from None
    if probe.returncode != 0:
        errors = [line for line in probe.stderr.splitlines() if line.startswith("ray.exceptions.")]
        reason = errors[-1].removeprefix("ray.exceptions.") if errors else f"exit code {probe.returncode}"
        if reason.startswith("AuthenticationError"):
            raise GridInputError(
                f"--address {address}: the Ray head wants its token: set RAY_AUTH_MODE=token and RAY_AUTH_TOKEN "
                "(or ~/.ray/auth_token) to the head's token, as on every node"
            )
        raise GridInputError(f"{not_a_head} ({reason[:120]}); {start_one}")


GCS_PROBE = "import sys; from ray._raylet import GcsClient; GcsClient(address=sys.argv[1]).internal_kv_get(b'ppg-viz', None, timeout=10)"
"""The child process of :func:`check_address`: Ray's own GCS client, one key read."""


def connect_ray(address: str | None) -> None:
    """``ray.init``: a Ray of this process's own, or the cluster at HOST:PORT; :class:`GridInputError` in one line if it fails.

    Without an address, ``ray.init()`` would join any cluster ``ray start`` left on this machine
    (and wait forever on one that died); ``"local"`` always starts a fresh one.
    """
    try:
        ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ray.exceptions.RayError) as error:
        reason = str(error).strip().splitlines()
        raise GridInputError(
            f"{'--address ' + address if address else 'local Ray'}: ray.init failed ({reason[-1][:160] if reason else type(error).__name__})"
        ) from None


@ray.remote(num_cpus=0)
def _write_probe(grid_dir: str, token: str) -> str:
    """On a node: read the driver's probe and answer with one of its own."""
    node = ray.get_runtime_context().get_node_id()
    seen = (Path(grid_dir) / f".probe-{token}").read_text() if (Path(grid_dir) / f".probe-{token}").is_file() else ""
    (Path(grid_dir) / f".probe-{token}-{node}").write_text(seen)
    return node


def check_shared_storage(grid_dir: Path) -> None:
    """Every alive node reads a file the driver wrote in GRID_DIR and writes one back; else GridInputError."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token = uuid.uuid4().hex
    probe = grid_dir / f".probe-{token}"
    probe.write_text(token)
    nodes = [node["NodeID"] for node in ray.nodes() if node["Alive"]]
    try:
        refs = [
            _write_probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)).remote(
                str(grid_dir.resolve()), token
            )
            for node in nodes
        ]
        ray.get(refs, timeout=ADDRESS_TIMEOUT_SECS)
        for node in nodes:
            answer = grid_dir / f".probe-{token}-{node}"
            if not answer.is_file() or answer.read_text() != token:
                raise GridInputError(
                    f"--out {grid_dir} is not on storage every Ray node sees (node {node[:8]} cannot share files with "
                    "this machine): put the grid folder on a shared file system mounted at the same path on every node"
                )
    except ray.exceptions.RayError as error:
        raise GridInputError(
            f"--out {grid_dir}: the storage probe on the cluster failed ({type(error).__name__})"
        ) from None
    finally:
        for path in grid_dir.glob(f".probe-{token}*"):
            path.unlink()


@dataclass(frozen=True)
class Submitted:
    key: RunKey
    run_dir: Path
    target_steps: int
    steps_at_start: int
    started: float
    attempt: int = 1


def format_secs(secs: float) -> str:
    secs = max(0, round(secs))
    return f"{secs // 3600}:{secs % 3600 // 60:02d}:{secs % 60:02d}"


def progress_line(manifest: Manifest, steps_per_second: float, remaining_steps: int) -> str:
    """``grid: 3 done, 2 running, 0 failed, 7 queued | 1234 env steps/s | ETA 0:12:34``."""
    counts = manifest.counts()
    eta = format_secs(remaining_steps / steps_per_second) if steps_per_second > 0 else "?"
    return (
        f"grid: {counts['done']} done, {counts['running']} running, {counts['failed']} failed, "
        f"{counts['queued']} queued | {steps_per_second:.0f} env steps/s | ETA {eta}"
    )


class GridWatcher(Protocol):
    """What watches a grid from its driver (:class:`ppg_viz.experiments.grid_live.GridView`)."""

    def update(self, manifest: Manifest, attempts: Mapping[str, int]) -> None:
        """After each look at the run folders; ``attempts``: run name -> its attempt (1 or 2)."""

    def event(self, key: RunKey, kind: str, line: str, *, attempt: int) -> None:
        """A run's line of grid.log: ``kind`` done, retry (``attempt``: the next) or failed."""


def run_grid(
    manifest: Manifest,
    grid_dir: Path,
    configs: dict[RunKey, dict[str, Any]],
    *,
    cpus_per_run: int,
    say: Callable[[str], None],
    watcher: GridWatcher | None = None,
) -> bool:
    """Run every not-yet-done run of ``configs`` on the connected Ray; True when all are done.

    ``configs`` maps each run to submit to its TrainConfig (as a dict); ``say`` prints a line;
    ``watcher`` (the live view) hears every look at the folders and every line of grid.log.
    Raises KeyboardInterrupt after cancelling every task when interrupted.
    """
    token = uuid.uuid4().hex
    task = ray.remote(train_run).options(num_cpus=cpus_per_run, max_retries=0)
    pending: dict[ray.ObjectRef, Submitted] = {}
    attempts: dict[str, int] = {}

    def submit(key: RunKey, attempt: int) -> None:
        run_dir = key.run_dir(grid_dir)
        submitted = Submitted(key, run_dir, _target_steps(configs[key]), env_steps_done(run_dir), time.time(), attempt)
        pending[task.remote(configs[key], token)] = submitted
        manifest.runs[key.name].state = "queued"
        attempts[key.name] = attempt

    for key in configs:
        submit(key, 1)
    manifest.save(grid_dir)
    started = time.time()
    done_steps = 0
    log = open(grid_dir / "grid.log", "a")  # noqa: SIM115  (closed in finally)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_SECS)
            for ref in ready:
                submitted = pending.pop(ref)
                entry = manifest.runs[submitted.key.name]
                try:
                    entry.epochs_done = ray.get(ref)["epochs_done"]
                    entry.state, entry.error = "done", ""
                    line = f"done    {submitted.key.name} in {time.time() - submitted.started:.1f} s, {entry.epochs_done} epochs"
                except ray.exceptions.RayError as error:
                    if submitted.attempt < ATTEMPTS:
                        submit(submitted.key, submitted.attempt + 1)
                        line = f"retry   {submitted.key.name} (attempt {submitted.attempt + 1} of {ATTEMPTS}) after: {_last_line(error)}"
                    else:
                        entry.state, entry.error = "failed", _last_line(error)
                        line = f"failed  {submitted.key.name} after {ATTEMPTS} attempts: {entry.error}"
                done_steps += env_steps_done(submitted.run_dir) - submitted.steps_at_start
                log.write(f"{datetime.now():%Y-%m-%d %H:%M:%S} {line}\n")
                log.flush()
                say(line)
                if watcher is not None:
                    watcher.event(submitted.key, line.split()[0], line, attempt=attempts[submitted.key.name])
            running_steps, remaining = 0, 0
            for submitted in pending.values():
                steps = env_steps_done(submitted.run_dir)
                if task_token(submitted.run_dir) == token:
                    manifest.runs[submitted.key.name].state = "running"
                running_steps += steps - submitted.steps_at_start
                remaining += submitted.target_steps - steps
            manifest.save(grid_dir)
            if watcher is not None:
                watcher.update(manifest, attempts)
            rate = (done_steps + running_steps) / max(time.time() - started, 1e-9)
            say(progress_line(manifest, rate, remaining))
    except KeyboardInterrupt:
        _cancel(pending, manifest, grid_dir, say)
        raise
    finally:
        log.close()
    return all(entry.state == "done" for entry in manifest.runs.values())


def task_token(run_dir: Path) -> str:
    """The token of the grid invocation whose task last started in ``run_dir`` ("" if none)."""
    try:
        return (run_dir / TASK_MARKER).read_text().split("\n")[0]
    except OSError:
        return ""


def _cancel(
    pending: dict[ray.ObjectRef, Submitted], manifest: Manifest, grid_dir: Path, say: Callable[[str], None]
) -> None:
    """Cancel every task (KeyboardInterrupt inside it), wait for them to close, mark them queued."""
    say(f"interrupted: stopping {len(pending)} run(s); each keeps its last whole epoch")
    for ref in pending:
        ray.cancel(ref)
    ray.wait(list(pending), num_returns=len(pending), timeout=CANCEL_WAIT_SECS)
    for submitted in pending.values():
        manifest.runs[submitted.key.name].state = "queued"
    manifest.save(grid_dir)


def _target_steps(config_data: dict[str, Any]) -> int:
    from ppg_core.config import TrainConfig
    from ppg_core.envs import DEFAULT_TOTAL_STEPS, env_family

    config = TrainConfig.from_dict(config_data)
    return config.total_epochs(DEFAULT_TOTAL_STEPS[env_family(config.env)]) * config.steps_per_epoch


def _last_line(error: BaseException) -> str:
    cause = getattr(error, "cause", None) or error
    text = f"{type(cause).__name__}: {cause}".strip().splitlines()
    return text[-1] if text else type(cause).__name__


class ProgressPrinter:
    """On a terminal the progress line redraws in place; elsewhere (a log file) it is printed
    at most every ``every_secs``, so a long grid's log stays readable. Other lines always print."""

    def __init__(self, every_secs: float = 60.0) -> None:
        self.every_secs = every_secs
        self.terminal = sys.stdout.isatty()
        self._last_printed = -float("inf")

    def __call__(self, line: str) -> None:
        is_progress = line.startswith("grid: ")
        if self.terminal:
            print("\r\033[K" + line, end="" if is_progress else "\n", flush=True)
        elif not is_progress or time.monotonic() - self._last_printed >= self.every_secs:
            print(line, flush=True)
            self._last_printed = time.monotonic() if is_progress else self._last_printed
