"""ppg-viz grid on real Ray with real envs at tiny budgets."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from ppg_viz.experiments.commands import GridCommand, RunFlags, grid

from .conftest import PPG_VIZ, free_port, free_ports
from .grid_folders import ENV, TINY, grid_rrd_contents


def grid_args(
    out: Path, *extra: str, epochs: int = 2, algos: tuple[str, ...] = ("ppg", "vpg"), seeds: str = "1-2"
) -> list[str]:
    return [PPG_VIZ, "grid", "--out", str(out), "--envs", ENV,
            "--algos", *algos, "--seeds", seeds, *TINY, "--epochs", str(epochs), *extra]  # fmt: skip


def manifest(out: Path) -> dict:
    return json.loads((out / "grid.json").read_text())


def epochs_of(run_dir: Path) -> int:
    return len((run_dir / "progress.csv").read_text().strip().splitlines()) - 1


def kept_epochs(run_dir: Path) -> int:
    """The epochs checkpoints/last.pt keeps (0 without one): where a resume starts. A run cut
    between an epoch's progress.csv row and its checkpoint redoes that epoch (RunFiles.truncate_to)."""
    from ppg_core.run_files import RunFiles

    if not (run_dir / "checkpoints" / "last.pt").is_file():
        return 0
    return int(RunFiles(run_dir).load_checkpoint()["epochs_done"])


def assert_complete(out: Path, epochs: int) -> None:
    runs = manifest(out)["runs"]
    assert sorted(runs) == [f"{ENV}/{a}/s{s}" for a in ("ppg", "vpg") for s in (1, 2)]
    assert {entry["state"] for entry in runs.values()} == {"done"}
    for name in runs:
        run_dir = out / "runs" / name
        assert epochs_of(run_dir) == epochs
        assert (run_dir / "checkpoints" / "last.pt").is_file() and (run_dir / "run.rrd").is_file()


def test_tiny_grid_on_local_ray_then_skips_finished_runs(tmp_path: Path) -> None:
    out = tmp_path / "grid"
    first = subprocess.run(grid_args(out), capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert_complete(out, 2)
    assert "4 done, 0 failed" in first.stdout
    assert len([line for line in (out / "grid.log").read_text().splitlines() if " done " in line]) == 4
    config = json.loads((out / "runs" / ENV / "ppg" / "s1" / "config.json").read_text())["config"]
    assert (config["steps_per_epoch"], config["num_workers"], config["torch_threads"]) == (200, 1, 1)
    before = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/s*/progress.csv")}
    again = subprocess.run(grid_args(out), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "4 run(s) done, 0 to run" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/s*/progress.csv")} == before


def task_pid(run_dir: Path) -> int | None:
    """The process id the run's task wrote into its marker (ppg_viz.experiments.grid.TASK_MARKER)."""
    from ppg_viz.experiments.grid import TASK_MARKER

    lines = (run_dir / TASK_MARKER).read_text().split() if (run_dir / TASK_MARKER).is_file() else []
    return int(lines[1]) if len(lines) == 2 else None


def is_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").is_dir() and "zombie" not in Path(f"/proc/{pid}/status").read_text()


def wait_for(condition, what: str, timeout: float, process: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process is None or process.poll() is None, f"the grid ended before {what}"
        assert time.monotonic() < deadline, f"no {what} within {timeout:.0f} s"
        time.sleep(0.5)


@pytest.mark.slow
@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_interrupted_grid_resumes_only_the_missing_runs(tmp_path: Path, signal_number: int) -> None:
    """SIGINT (exit 130) or SIGKILL mid-way: no run's process outlives the grid, every run keeps its
    last epoch, and the same command finishes only what is missing, each cut run from its checkpoint."""
    out, epochs_total = tmp_path / "grid", 40
    # Enough epochs that the runs are still going when their processes end: after a SIGKILL of
    # the driver, Ray takes seconds to end its tasks, time enough for 10 tiny epochs (seen).
    # A grid started with SIGINT ignored keeps it ignored (Python leaves an inherited SIG_IGN, as
    # nohup and a shell's background jobs rely on), and a test run started in the background
    # hands SIG_IGN down to every process it starts (seen: the grid ran to its end and exited 0).
    # Ctrl-C reaches a foreground process with SIGINT at its default: start the grid so. A handler
    # of this process's own becomes the default in the child at exec.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen(
            grid_args(out, epochs=epochs_total), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    finally:
        signal.signal(signal.SIGINT, previous)
    progress_files = lambda: [p for p in out.glob("runs/*/*/s*/progress.csv") if p.is_file()]  # noqa: E731
    wait_for(lambda: any(epochs_of(p.parent) >= 2 for p in progress_files()), "run with 2 epochs", 240, process)
    pids = [pid for p in progress_files() if (pid := task_pid(p.parent)) is not None]
    process.send_signal(signal_number)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == (130 if signal_number == signal.SIGINT else -signal.SIGKILL), stderr
    wait_for(lambda: not any(is_alive(pid) for pid in pids), "end of every run's process", 60)
    states = {entry["state"] for entry in manifest(out)["runs"].values()}
    assert states <= {"done", "queued", "running"} and states != {"done"}
    if signal_number == signal.SIGINT:
        assert "running" not in states  # the driver marked its cancelled runs
    cut = {p.parent: epochs_of(p.parent) for p in progress_files()}
    assert any(0 < epochs < epochs_total for epochs in cut.values()), cut
    kept = {run_dir: kept_epochs(run_dir) for run_dir in cut}
    assert all(cut[run_dir] - 1 <= epochs <= cut[run_dir] for run_dir, epochs in kept.items())
    done_before = {n for n, e in manifest(out)["runs"].items() if e["state"] == "done"}
    resumed = subprocess.run(grid_args(out, epochs=epochs_total), capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(done_before)} run(s) done, {4 - len(done_before)} to run" in resumed.stdout
    assert_complete(out, epochs_total)
    for run_dir, epochs in kept.items():
        if epochs > 0 and run_dir.relative_to(out / "runs").as_posix() not in done_before:
            resumed_at = re.findall(r"resumed at epoch (\d+)", (run_dir / "events.jsonl").read_text())
            # From its checkpoint: at most the epoch in flight is redone.
            assert resumed_at and int(resumed_at[0]) == epochs


def test_a_run_that_fails_twice_is_reported_and_left_out_of_the_report(tmp_path: Path) -> None:
    """A real failure: seed 2's run folder path is taken by a file, so its task cannot make the folder."""
    from ppg_viz.experiments.commands import ReportCommand, grid_spec, report
    from ppg_viz.experiments.manifest import Manifest

    out = tmp_path / "grid"
    out.mkdir()
    flags = RunFlags(steps_per_epoch=200, num_envs=1, epochs=1)
    Manifest.new(grid_spec(GridCommand(out=out, envs=(ENV,), algos=("vpg",), seeds=("1-2",), train=flags))).save(out)
    blocked = out / "runs" / ENV / "vpg" / "s2"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("not a folder")
    args = grid_args(out, epochs=1, algos=("vpg",), seeds="1-2")
    result = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stderr
    log = (out / "grid.log").read_text()
    assert re.search(rf"retry   {ENV}/vpg/s2 \(attempt 2 of 2\) after: NotADirectoryError", log), log
    assert re.search(rf"failed  {ENV}/vpg/s2 after 2 attempts: NotADirectoryError", log), log
    assert f"done    {ENV}/vpg/s1" in log
    runs = manifest(out)["runs"]
    assert runs[f"{ENV}/vpg/s1"]["state"] == "done" and runs[f"{ENV}/vpg/s2"]["state"] == "failed"
    assert "NotADirectoryError" in runs[f"{ENV}/vpg/s2"]["error"]
    assert f"failed: {ENV}/vpg/s2: NotADirectoryError" in result.stderr and "1 done, 1 failed" in result.stdout
    assert report(ReportCommand(grid_dir=out)) == 0
    text = (out / "report" / "report.md").read_text()
    assert f"- {ENV}/vpg/s2: failed (NotADirectoryError" in text and "left out of the table and the figures" in text


@pytest.mark.slow
def test_a_run_whose_process_dies_is_retried_once_from_its_checkpoint(tmp_path: Path) -> None:
    """SIGKILL of one run's own process (the Ray worker): the grid logs a retry, the run resumes from last.pt."""
    out = tmp_path / "grid"
    args = grid_args(out, epochs=12, algos=("vpg",), seeds="1")
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run_dir = out / "runs" / ENV / "vpg" / "s1"
    wait_for(lambda: (run_dir / "progress.csv").is_file() and epochs_of(run_dir) >= 2, "second epoch", 240, process)
    pid = task_pid(run_dir)
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    log = (out / "grid.log").read_text()
    assert re.search(rf"retry   {ENV}/vpg/s1 \(attempt 2 of 2\) after: \w+", log) and f"done    {ENV}/vpg/s1" in log
    assert task_pid(run_dir) != pid and epochs_of(run_dir) == 12
    assert re.findall(r"resumed at epoch (\d+)", (run_dir / "events.jsonl").read_text())
    # The grid's view: each epoch once and in order across the retry, which it names.
    contents = grid_rrd_contents(out / "grid.rrd")
    for metric in ("return", "entropy", "kl"):
        assert [row["epoch"] for row in contents[f"runs/{ENV}/vpg/s1/{metric}"] if "value" in row] == list(range(12))
    assert any(row["text"].startswith(f"retry   {ENV}/vpg/s1 (attempt 2 of 2)") for row in contents["grid/events"])
    assert f"| {ENV}/vpg/s1 | done | 2 | 12 | retried after: " in contents["grid/status"][-1]["text"]


def process_table() -> dict[int, tuple[int, int]]:
    """Every live process now (zombies left out): pid -> (parent pid, start time in clock ticks;
    a pid with its start time names one process, even once the pid is reused)."""
    table = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)", which may hold spaces
        except (OSError, IndexError):
            continue  # ended meanwhile
        if fields[0] != "Z":
            table[int(stat.parent.name)] = (int(fields[1]), int(fields[19]))
    return table


def alive(processes: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """Those of ``processes`` (pid, start time) still running."""
    return processes & {(pid, started) for pid, (_, started) in process_table().items()}


def descendants(pid: int) -> set[tuple[int, int]]:
    """(pid, start time) of every process below ``pid``, however deep."""
    table = process_table()
    found: set[tuple[int, int]] = set()
    parents = {pid}
    while parents:
        children = {(child, started) for child, (parent, started) in table.items() if parent in parents}
        children -= found
        found |= children
        parents = {child for child, _ in children}
    return found


HEAD_PORT_FLAGS = ("--node-manager-port", "--object-manager-port", "--dashboard-agent-listen-port",
                   "--dashboard-agent-grpc-port", "--metrics-export-port", "--runtime-env-agent-port")  # fmt: skip
"""The ports of a Ray head besides its GCS port. Not the client server's (10001): it needs
``ray[client]``, which is not installed, and does not start without it; the worker ports are
drawn from a range."""


@contextlib.contextmanager
def ray_head(tmp_path: Path, env: dict[str, str]) -> Iterator[int]:
    """A Ray head of this test's own; yields its GCS port.

    ``ray start --head --block`` leads a session of its own, on free ports (a fixed default, such
    as the dashboard agent's 52365, may be held by another Ray on the machine)
    and with a temp dir of its own (not /tmp/ray, whose ray_current_cluster a plain
    ``ray.init()`` elsewhere would join). It is stopped by signalling that process group alone
    (``ray stop`` would stop every Ray on the machine), then waited for until none of the
    processes it started is left.
    """
    gcs, *others = free_ports(1 + len(HEAD_PORT_FLAGS))
    port_flags = ["--port", str(gcs)]
    for flag, port in zip(HEAD_PORT_FLAGS, others, strict=True):
        port_flags += [flag, str(port)]
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths must fit in 107 bytes
    log = tmp_path / "ray-head.log"
    with open(log, "w") as output:
        head = subprocess.Popen(
            [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", *port_flags, "--num-cpus", "2",
             "--include-dashboard", "false", "--temp-dir", temp_dir],
            stdout=output, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while "--block" not in log.read_text():  # printed once the head is up
            assert head.poll() is None, f"ray start --head failed:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"no Ray head within 120 s:\n{log.read_text()[-3000:]}"
            time.sleep(0.2)
        yield gcs
    finally:
        started = descendants(head.pid)
        with contextlib.suppress(ProcessLookupError):  # a head that failed may have left no group
            os.killpg(head.pid, signal.SIGTERM)  # the group the head leads, and nothing else
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=30)
        deadline = time.monotonic() + 60
        while (left := alive(started)) and time.monotonic() < deadline:
            time.sleep(0.5)
        for pid, _ in left:  # only processes this head started (pid and start time both match)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert not left, f"{len(left)} process(es) of the Ray head outlived it by 60 s: {sorted(left)}"


@pytest.mark.slow
def test_tiny_grid_on_a_ray_cluster_joined_with_address(tmp_path: Path) -> None:
    """A real head with token authentication: a driver without the token is one line, exit 2; with
    RAY_AUTH_MODE=token and RAY_AUTH_TOKEN (as the README tells) the grid runs on the cluster."""
    import secrets

    token = secrets.token_hex(32)
    plain = {k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_ADDRESS")}
    with_token = {**plain, "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token}
    with ray_head(tmp_path, with_token) as port:
        out = tmp_path / "grid"
        address = ["--address", f"127.0.0.1:{port}"]
        refused = subprocess.run(grid_args(out, *address), capture_output=True, text=True, timeout=120, env=plain)
        assert refused.returncode == 2, refused.stderr
        line = [line for line in refused.stderr.splitlines() if not line.startswith("[")]  # Ray's own native log
        assert len(line) == 1 and "wants its token" in line[0] and "RAY_AUTH_TOKEN" in line[0], refused.stderr
        assert not out.exists()
        result = subprocess.run(grid_args(out, *address), capture_output=True, text=True, timeout=300, env=with_token)
        assert result.returncode == 0, result.stderr
        assert_complete(out, 2)
        assert not list(out.glob(".probe-*")), "the storage probe cleans up after itself"


def bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], **changes: object) -> str:
    values: dict = {
        "out": tmp_path / "g",
        "envs": (ENV,),
        "algos": ("ppg",),
        "seeds": ("1",),
        "train": RunFlags(steps_per_epoch=200, num_envs=1, epochs=1),
    }
    values.update(changes)
    assert grid(GridCommand(**values)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in lines[0]
    return lines[0]


def test_bad_input_is_one_line_exit_2_and_nothing_started(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = bad(tmp_path, capsys, envs=(ENV, "HoperBulletEnv-v0"))
    assert "HoperBulletEnv-v0" in line and "did you mean" in line and "HopperBulletEnv-v0" in line
    assert "empty range" in bad(tmp_path, capsys, seeds=("5-3",))
    assert "malformed" in bad(tmp_path, capsys, seeds=("1-x",))
    assert "empty" in bad(tmp_path, capsys, seeds=())
    assert "no Ray head answers" in bad(tmp_path, capsys, address=f"127.0.0.1:{free_port()}")
    assert "--web-port must be a TCP port" in bad(tmp_path, capsys, web_port=70000)
    assert not (tmp_path / "g").exists()


def test_an_address_that_accepts_connections_but_is_not_ray(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A listener that accepts and never answers (what a proxy or another server looks like to a
    TCP probe): refused once the deadline passes, here shortened from 30 s to 3 s."""
    import threading

    import ppg_viz.experiments.grid as grid_module

    monkeypatch.setattr(grid_module, "ADDRESS_TIMEOUT_SECS", 3.0)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        accepted: list[socket.socket] = []

        def accept_and_hold() -> None:
            try:
                while True:
                    accepted.append(listener.accept()[0])
            except OSError:  # the listener closed at the end of the test
                pass

        threading.Thread(target=accept_and_hold, daemon=True).start()
        started = time.monotonic()
        line = bad(tmp_path, capsys, address=f"127.0.0.1:{listener.getsockname()[1]}")
    assert "no Ray head answers" in line and "no Ray answer within 3 s" in line
    assert time.monotonic() - started < 15 and accepted
    assert not (tmp_path / "g").exists()


def test_a_folder_of_another_grid_spec_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ppg_viz.experiments.commands import grid_spec
    from ppg_viz.experiments.manifest import Manifest

    out = tmp_path / "g"
    out.mkdir()
    first = GridCommand(
        out=out, envs=(ENV,), algos=("ppg",), seeds=("1",), train=RunFlags(steps_per_epoch=200, num_envs=1, epochs=1)
    )
    Manifest.new(grid_spec(first)).save(out)
    before = (out / "grid.json").read_text()
    line = bad(tmp_path, capsys, seeds=("1-2",), train=RunFlags(steps_per_epoch=400, num_envs=1, epochs=1))
    assert "different grid" in line and "seeds" in line and "--steps-per-epoch" in line
    assert (out / "grid.json").read_text() == before
