"""`ppg-viz train` when one of its parts is killed for real: the run stops cleanly or goes on, and says so once.

The parts: an env worker, the rerun server, the robot render process (SIGKILL), the trainer
itself stalled (SIGSTOP, 45 s, then SIGCONT), and every browser tab closed (a real Chromium).
What a rerun server holds is read back by a real client of it, ``rerun --save FILE URL``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from .conftest import (
    PAGE_TIMEOUT_MS,
    VIEWER_URL,
    assert_shows_the_plane,
    child_pids,
    chromium_page,
    class_pixels,
    needs_chromium,
    port_flags,
    save_what_the_server_holds,
    screenshot_of_viewer,
)

URL = VIEWER_URL

FAST = [
    "--env",
    "InvertedPendulumBulletEnv-v0",
    "--steps-per-epoch",
    "400",
    "--num-envs",
    "4",
    "--num-workers",
    "2",
    "--max-iterations",
    "5",
    "--value-iterations",
    "3",
    "--no-open",
    "--no-control-room",
    "--no-robot",
]
HEADLESS = ["--no-viewer", "--no-control-room", "--no-robot", "--no-open"]


def live_ports() -> list[str]:
    """Flags for the rerun server's gRPC and web ports and the control room's, free now (never
    fixed ones, which another program or test may hold)."""
    return port_flags("--port", "--web-port", "--control-port")


def start_train(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", "train", *FAST, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def command_line(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def wait_for_epochs(process: subprocess.Popen[str], run_dir: Path, epochs: int, timeout_secs: float = 120) -> None:
    progress = run_dir / "progress.csv"
    deadline = time.monotonic() + timeout_secs
    while not (progress.exists() and len(progress.read_text().splitlines()) > epochs):
        assert process.poll() is None, process.communicate()[1]
        assert time.monotonic() < deadline, f"no {epochs} epochs in {timeout_secs} s"
        time.sleep(0.05)


def events(run_dir: Path) -> list[dict[str, object]]:
    """The run's events (a run that had none has no events.jsonl)."""
    path = run_dir / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_killing_an_env_worker_stops_the_run_with_one_line_and_resume_continues(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process = start_train("--epochs", "500", "--no-viewer", "--out", str(run_dir))
    try:
        wait_for_epochs(process, run_dir, 2)
        workers = [pid for pid in child_pids(process.pid) if "multiprocessing.spawn" in command_line(pid)]
        assert len(workers) == 2, [command_line(pid) for pid in child_pids(process.pid)]
        os.kill(workers[1], signal.SIGKILL)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 3, stderr
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert (
        f"env worker 1 (pid {workers[1]}, InvertedPendulumBulletEnv-v0, envs 2-3) died (killed by SIGKILL)" in lines[0]
    )
    assert f"continue with: ppg-viz train --resume {run_dir}" in lines[0]
    died = [event for event in events(run_dir) if event["kind"] == "env_worker_died"]
    assert len(died) == 1 and "killed by SIGKILL" in str(died[0]["message"])

    import torch

    epochs_done = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)["epochs_done"]
    assert epochs_done >= 2
    resumed = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppg_viz.cli",
            "train",
            "--resume",
            str(run_dir),
            "--epochs",
            str(epochs_done + 1),
            *HEADLESS,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert resumed.returncode == 0, resumed.stderr
    rows = [int(row.split(",")[0]) for row in (run_dir / "progress.csv").read_text().splitlines()[1:]]
    assert rows == list(range(epochs_done + 1))


def start_logged(folder: Path, *args: str, fast: list[str] = FAST) -> subprocess.Popen[str]:
    """``ppg-viz train`` with its stdout and stderr in files of ``folder`` (read while it runs)."""
    return subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", "train", *fast, *args],
        stdout=(folder / "stdout.txt").open("w"),
        stderr=(folder / "stderr.txt").open("w"),
        text=True,
        start_new_session=True,
    )


def wait_until(condition: Callable[[], bool], what: str, process: subprocess.Popen[str], timeout_secs: float) -> None:
    deadline = time.monotonic() + timeout_secs
    while not condition():
        assert process.poll() is None, f"ppg-viz exited with {process.returncode} before {what}"
        assert time.monotonic() < deadline, f"no {what} in {timeout_secs} s"
        time.sleep(0.1)


def ports_of(server: int) -> tuple[int, int]:
    """The gRPC port a ``rerun --serve-web`` process was started on, and that of rerun's own page
    server (ppg-viz serves the page users open from it: app/rerun/page.py)."""
    words = command_line(server).split()
    return int(words[words.index("--port") + 1]), int(words[words.index("--web-viewer-port") + 1])


def our_lines(folder: Path) -> list[str]:
    return [line for line in (folder / "stderr.txt").read_text().splitlines() if line.startswith("ppg-viz:")]


def epochs_on_server(grpc_url: str, save_to: Path, last_epoch: int, timeout_secs: float = 60) -> set[int]:
    """The epochs a rerun server holds, read by a real client of it (``rerun --save FILE URL``
    saves what the server sends a newly connected viewer): waits until ``last_epoch`` came."""
    from ppg_viz.rerun.rrd import RrdError, read_run

    client = save_what_the_server_holds(grpc_url, save_to)
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + timeout_secs
        while last_epoch not in seen and time.monotonic() < deadline:
            time.sleep(0.5)
            try:
                seen = set(read_run(save_to).scalar("epoch/stop_iteration")["epoch"].astype(int))
            except (RrdError, KeyError):
                continue
    finally:
        os.killpg(client.pid, signal.SIGKILL)
        client.wait()
    return seen


def stop_serving(process: subprocess.Popen[str]) -> None:
    """End a run that keeps serving its view (--serve-secs): SIGTERM, as Ctrl-C would."""
    try:
        os.kill(process.pid, signal.SIGTERM)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)


def assert_complete(run_dir: Path, epochs: int) -> None:
    from ppg_viz.rerun.rrd import check_rrd, read_run

    assert len((run_dir / "progress.csv").read_text().splitlines()) == epochs + 1
    assert not check_rrd(run_dir / "run.rrd").truncated
    assert set(read_run(run_dir / "run.rrd").scalar("epoch/stop_iteration")["epoch"]) == set(range(epochs))


def test_a_killed_rerun_server_is_restarted_on_its_ports_with_the_whole_run_and_training_goes_on(
    tmp_path: Path,
) -> None:
    run_dir, epochs = tmp_path / "run", 12
    flags = live_ports()
    web_port = int(flags[flags.index("--web-port") + 1])
    process = start_logged(tmp_path, "--epochs", str(epochs), "--out", str(run_dir), "--serve-secs", "120", *flags)
    try:
        wait_for_epochs(process, run_dir, 2)
        (server,) = [pid for pid in child_pids(process.pid) if "--serve-web" in command_line(pid)]
        ports = ports_of(server)
        os.killpg(server, signal.SIGKILL)  # the console script and the native server under it
        wait_until(lambda: "training done" in (tmp_path / "stdout.txt").read_text(), "end of training", process, 120)
        servers = lambda: [pid for pid in child_pids(process.pid) if "--serve-web" in command_line(pid)]  # noqa: E731
        wait_until(lambda: len(servers()) == 1 and server not in servers(), "a restarted server alone", process, 60)
        (restarted,) = servers()
        assert ports_of(restarted)[0] == ports[0]
        seen = epochs_on_server(f"rerun+http://127.0.0.1:{ports[0]}/proxy", tmp_path / "client.rrd", epochs - 1)
    finally:
        stop_serving(process)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr and "ERROR" not in stderr, stderr
    assert our_lines(tmp_path) == [
        f"ppg-viz: live view lost: the rerun server (pid {server}) killed by SIGKILL; restarted it with the run so "
        f"far; an open page reloads by itself: "
        f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{ports[0]}%2Fproxy"
    ], stderr
    assert [event["kind"] for event in events(run_dir)].count("live_view_lost") == 1
    assert seen == set(range(epochs)), "the restarted server shows the run before the kill (from run.rrd) and after"
    assert_complete(run_dir, epochs)


def test_a_rerun_server_ends_with_the_process_that_started_it_even_when_that_is_sigkilled(tmp_path: Path) -> None:
    grpc, web = (int(port) for port in port_flags("--port", "--web-port")[1::2])
    starter = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from ppg_viz.rerun.viewer import RerunWebViewer; "
         f"viewer = RerunWebViewer.start(grpc_port={grpc}, web_port={web}); print(viewer.process.pid, flush=True); "
         "time.sleep(600)"],
        stdout=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    assert starter.stdout is not None
    group = int(starter.stdout.readline())
    in_group = lambda: subprocess.run(["pgrep", "-g", str(group)], capture_output=True, text=True).stdout.split()  # noqa: E731
    assert len(in_group()) >= 2, "the guard and the server under it"
    os.killpg(starter.pid, signal.SIGKILL)  # the starter's own group only: the server has a session of its own
    starter.wait()
    deadline = time.monotonic() + 20
    while in_group() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not in_group(), f"the server outlived its starter: {in_group()}"


@pytest.mark.slow
def test_a_trainer_stalled_45_s_re_connects_its_live_stream_by_itself_and_says_so_once(tmp_path: Path) -> None:
    run_dir, epochs = tmp_path / "run", 12
    process = start_logged(
        tmp_path, "--epochs", str(epochs), "--out", str(run_dir), "--serve-secs", "120", *live_ports()
    )
    try:
        wait_for_epochs(process, run_dir, 2)
        os.kill(process.pid, signal.SIGSTOP)  # a laptop suspended mid-run; the rerun server goes on
        time.sleep(45)  # rerun's server dropped a stream quiet for 30 s in 3 tries of 4, for 22 s in none
        os.kill(process.pid, signal.SIGCONT)
        wait_until(lambda: "training done" in (tmp_path / "stdout.txt").read_text(), "end of training", process, 120)
        (server,) = [pid for pid in child_pids(process.pid) if "--serve-web" in command_line(pid)]
        grpc_port, _ = ports_of(server)
        seen = epochs_on_server(f"rerun+http://127.0.0.1:{grpc_port}/proxy", tmp_path / "client.rrd", epochs - 1)
    finally:
        os.kill(process.pid, signal.SIGCONT)
        stop_serving(process)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr and "ERROR" not in stderr, stderr
    (line,) = our_lines(tmp_path)
    assert line.startswith("ppg-viz: live view re-connected: the stream to the rerun server (pid "), line
    (back,) = [event for event in events(run_dir) if event["kind"] == "live_view_back"]
    assert "live_view_lost" not in [event["kind"] for event in events(run_dir)]
    recovered_at = int(str(back["epoch"]))
    assert 0 in seen and set(range(recovered_at, epochs)) <= seen, (recovered_at, sorted(seen))
    assert_complete(run_dir, epochs)


def niceness(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])  # field 19 of proc(5)


def test_killing_the_robot_render_process_says_so_once_and_training_and_run_rrd_go_on(tmp_path: Path) -> None:
    run_dir, epochs = tmp_path / "run", 10
    with_robot = [arg for arg in FAST if arg != "--no-robot"]
    process = start_logged(
        tmp_path,
        *("--epochs", str(epochs), "--out", str(run_dir), "--no-viewer", "--robot-every", "1", "--robot-frames", "5"),
        fast=with_robot,
    )
    try:
        wait_for_epochs(process, run_dir, 2)
        niced = lambda: [pid for pid in child_pids(process.pid) if niceness(pid) == 19]  # noqa: E731
        wait_until(lambda: bool(niced()), "render process at the lowest priority", process, 60)
        (renderer,) = niced()
        os.kill(renderer, signal.SIGKILL)
        process.wait(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert our_lines(tmp_path) == [
        f"ppg-viz: robot view lost: the render process (pid {renderer}) killed by SIGKILL; training goes on "
        "without robot clips (run.rrd keeps the frames rendered so far)"
    ], stderr
    assert [event["kind"] for event in events(run_dir)].count("robot_view_lost") == 1
    assert_complete(run_dir, epochs)


@needs_chromium
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/conftest.py)
def test_the_live_view_draws_the_plane_and_closing_every_tab_leaves_training_running(tmp_path: Path) -> None:
    """One training run, one Chromium (each costs a minute or more on 2 cores): the live view
    draws the current plane while training goes on; the control room opens beside it; then every
    tab closes and training goes on, saying nothing of a lost view."""

    run_dir = tmp_path / "run"
    with_room = [arg for arg in FAST if arg != "--no-control-room"]
    # The trainer in one process, at a person's pace of epochs: beside the other test worker, a
    # software-rendered Chromium starved by 4 busy processes, and fed 6 epochs a second of 400
    # steps, took over 2 minutes to show rerun's page. (Not niced: that nices its rerun server
    # too, which then fell behind the page and was restarted.)
    with_room[with_room.index("--num-workers") + 1] = "1"
    with_room[with_room.index("--steps-per-epoch") + 1] = "2000"
    process = start_logged(tmp_path, "--epochs", "1000", "--out", str(run_dir), *live_ports(), fast=with_room)
    stdout = tmp_path / "stdout.txt"
    rows = lambda: len((run_dir / "progress.csv").read_text().splitlines())  # noqa: E731
    try:
        wait_until(lambda: "control room: " in stdout.read_text(), "the control room's address", process, 90)
        printed = stdout.read_text()
        live_url = next(match.group(1) for match in map(URL.search, printed.splitlines()) if match)
        room_url = next(line.split(": ", 1)[1] for line in printed.splitlines() if line.startswith("control room: "))

        def open_the_control_room_too(page, _image) -> None:  # type: ignore[no-untyped-def]
            room = page.context.browser.new_page()  # the same Chromium
            room.goto(room_url)
            room.wait_for_selector("canvas", timeout=120_000)  # viser's scene draws in one
            wait_for_epochs(process, run_dir, rows())  # both pages receive while training goes on

        image = screenshot_of_viewer(live_url, "live_view", then=open_the_control_room_too)  # closes the browser
        assert process.poll() is None, "still training while the page shows it"
        epochs_closed = rows()
        wait_for_epochs(process, run_dir, epochs_closed + 3, timeout_secs=60)
        os.kill(process.pid, signal.SIGTERM)  # Ctrl-C: the run stops with its checkpoint
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert_shows_the_plane(image)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "ERROR" not in stderr, stderr
    assert our_lines(tmp_path) == [], stderr
    assert not {"live_view_lost", "live_view_back"} & {str(event["kind"]) for event in events(run_dir)}


def class_colours(page, screenshot: Path, timeout_secs: float = 90) -> dict[int, int]:  # type: ignore[no-untyped-def]
    """Pixels of each quadrant's class colour on a live view's page, once all four are drawn
    (at least 20 pixels each) or the time is up; the last screenshot is kept at ``screenshot``."""
    from io import BytesIO

    import numpy as np
    from PIL import Image

    from ppg_core.plane import PointClass

    deadline = time.monotonic() + timeout_secs
    while True:
        page.wait_for_timeout(2_000)
        image = np.asarray(Image.open(BytesIO(page.screenshot(path=str(screenshot)))).convert("RGB"))
        quadrants = (PointClass.Q1, PointClass.Q2, PointClass.Q3, PointClass.Q4)
        seen = {int(class_id): int(class_pixels(image, class_id).sum()) for class_id in quadrants}
        if all(count >= 20 for count in seen.values()) or time.monotonic() > deadline:
            return seen


@pytest.mark.slow  # 3 minutes: a 45 s stall and two software-rendered pages
@needs_chromium
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/conftest.py)
def test_after_a_stall_the_live_plane_keeps_its_class_colours_in_chromium(tmp_path: Path) -> None:
    """Stopped 45 s, the trainer's stream is dropped by the server and re-connects; the page left
    open, and a page opened after, draw the four classes in their own colours as before (with
    the fixed parts sent again, rerun drew them in its default palette)."""
    fast = list(FAST)
    fast[fast.index("--num-workers") + 1] = "1"
    fast[fast.index("--steps-per-epoch") + 1] = "2000"
    process = start_logged(tmp_path, "--epochs", "1000", "--out", str(tmp_path / "run"), *live_ports(), fast=fast)
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"

    try:
        wait_until(lambda: URL.search(stdout.read_text()) is not None, "the live view's address", process, 90)
        url = URL.search(stdout.read_text()).group(1)  # type: ignore[union-attr]
        # Two software-drawn pages, one loading the whole run: a screenshot took over 30 s once.
        with chromium_page(url) as page:
            before = class_colours(page, tmp_path / "before.png")
            os.kill(process.pid, signal.SIGSTOP)  # the trainer only: the rerun server goes on and drops it
            time.sleep(45)
            os.kill(process.pid, signal.SIGCONT)
            wait_until(lambda: "live view re-connected" in stderr.read_text(), "the re-connection", process, 120)
            after = class_colours(page, tmp_path / "after.png")
            # Closed first: two software-drawn pages beside training, one loading the whole run,
            # left the late one's canvas drawing for the whole 180 s wait (2 failures in 3).
            browser = page.context.browser  # a page's context closes with it
            page.close()
            late = browser.new_page(viewport={"width": 1600, "height": 900})
            late.set_default_timeout(PAGE_TIMEOUT_MS)
            late.goto(url)
            late.wait_for_selector("canvas", timeout=180_000)
            opened_after = class_colours(late, tmp_path / "opened_after.png")
    finally:
        os.kill(process.pid, signal.SIGCONT)
        os.killpg(process.pid, signal.SIGKILL)  # its rerun servers end with it (their guard sees its pipe close)
    for name, seen in (("before", before), ("after the stall", after), ("opened after it", opened_after)):
        assert all(count >= 20 for count in seen.values()), f"{name}: pixels per class colour {seen}"


@needs_chromium
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/conftest.py)
def test_a_page_left_open_reloads_by_itself_when_its_rerun_server_is_restarted(tmp_path: Path) -> None:
    """The rerun server is killed mid-run; ppg-viz restarts it on its ports with the run so far.
    rerun's page does not re-connect by itself: ppg-viz's page script sees the new server and
    reloads, and the page draws the four classes in their own colours, as when first opened."""
    fast = list(FAST)
    fast[fast.index("--num-workers") + 1] = "1"
    fast[fast.index("--steps-per-epoch") + 1] = "2000"
    process = start_logged(tmp_path, "--epochs", "1000", "--out", str(tmp_path / "run"), *live_ports(), fast=fast)
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"

    try:
        wait_until(lambda: URL.search(stdout.read_text()) is not None, "the live view's address", process, 90)
        url = URL.search(stdout.read_text()).group(1)  # type: ignore[union-attr]
        with chromium_page(url) as page:
            before = class_colours(page, tmp_path / "before.png")
            page.evaluate("window.__opened_before_the_restart = true")  # a reload clears it
            (server,) = [pid for pid in child_pids(process.pid) if "--serve-web" in command_line(pid)]
            os.killpg(server, signal.SIGKILL)
            wait_until(lambda: "live view lost" in stderr.read_text(), "the restart", process, 60)
            # Polled every second, not at each frame: a page behind a live stream draws few of them.
            page.wait_for_function("window.__opened_before_the_restart === undefined", polling=1000, timeout=150_000)
            page.wait_for_selector("canvas", timeout=180_000)
            after = class_colours(page, tmp_path / "after_the_restart.png")
            note = page.locator("#ppg-viz-note").count()
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # its rerun servers end with it (their guard sees its pipe close)
    for name, seen in (("before", before), ("after the restart", after)):
        assert all(count >= 20 for count in seen.values()), f"{name}: pixels per class colour {seen}"
    assert note == 0, "the page says its server does not answer, though the restarted one does"


def a_viewer_that_reads_nothing(grpc_port: int) -> socket.socket:
    """A client of the server's stream that never reads it: rerun's server sends each viewer the
    run so far and then what arrives, and while one is a full queue behind it takes no more
    data, as it does for a page that loads a long run in software. grpc-web over HTTP/1.1 (the
    server accepts it for browsers), with a small receive buffer so the kernel holds little."""
    reader = socket.socket()
    reader.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader.connect(("127.0.0.1", grpc_port))
    reader.sendall(
        b"POST /rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        b"Content-Type: application/grpc-web+proto\r\nX-Grpc-Web: 1\r\nContent-Length: 5\r\n\r\n\x00\x00\x00\x00\x00"
    )  # an empty ReadMessagesRequest, framed as gRPC frames a message
    reader.settimeout(30)
    answer = b""
    while b"\r\n\r\n" not in answer:  # the server answers once it has subscribed this viewer
        answer += reader.recv(1)
    assert answer.startswith(b"HTTP/1.1 200"), answer
    return reader


def log_a_round(stream, round_: int) -> None:  # type: ignore[no-untyped-def]
    """1000 messages of 8 kB (one row a chunk). How many rounds a server held back by a viewer
    that reads nothing takes before it takes no more depends on the machine's socket buffers
    and HTTP/2 windows (4 were enough here alone, not beside another test)."""
    import numpy as np
    import rerun as rr

    points = rr.Points2D(np.zeros((1000, 2), np.float32))
    for step in range(round_ * 1000, (round_ + 1) * 1000):
        stream.set_time("step", sequence=step)
        stream.log("points", points)


def flood_until_held_back(grpc_url: str):  # type: ignore[no-untyped-def]
    """A stream of its own that logs rounds to the server at ``grpc_url`` until a flush times
    out: a viewer that reads nothing holds it back from then on. Returns the stream (keep it
    open: dropping it may wait for the server)."""
    import rerun as rr

    flood = rr.RecordingStream("ppg-viz-test", batcher_config=rr.ChunkBatcherConfig(flush_num_rows=1))
    flood.set_sinks(rr.GrpcSink(grpc_url))
    for round_ in range(40):  # past the server's queue of 1024 and the buffers
        log_a_round(flood, round_)
        try:
            flood.flush(timeout_sec=2.0)
        except RuntimeError as error:
            assert "timed out" in str(error), error
            return flood
    raise AssertionError("the server took 40 rounds: no viewer holds it back")


def test_a_rerun_server_held_back_by_a_viewer_is_waited_for_and_a_stopped_one_is_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A flush that times out while the server answers keeps the stream (restarted, every open
    page would load the whole run again and hold the new server back the same way); what it
    held arrives once the slow viewer is gone. A server that answers nothing (stopped) is not
    waited for, nor one held back longer than the limit."""
    import rerun as rr

    from ppg_viz.rerun import live as live_module
    from ppg_viz.rerun.live import LiveView, StreamBehind, flush_live_stream
    from ppg_viz.rerun.viewer import RerunWebViewer

    monkeypatch.setattr(live_module, "LIVE_FLUSH_SECS", 3.0)
    grpc, web = (int(port) for port in port_flags("--port", "--web-port")[1::2])
    live = LiveView(RerunWebViewer.start(grpc_port=grpc, web_port=web), tmp_path / "run.rrd")
    server = live.viewer.process.pid
    try:
        reader = a_viewer_that_reads_nothing(grpc)
        stream = rr.RecordingStream("ppg-viz-test", batcher_config=rr.ChunkBatcherConfig(flush_num_rows=1))
        stream.set_sinks(rr.GrpcSink(live.grpc_url))
        outcomes: list[object] = []
        for round_ in range(40):  # until the server takes no more: past its queue of 1024 and the buffers
            log_a_round(stream, round_)
            outcomes.append(flush_live_stream(stream, live))
            if outcomes[-1] is not None:
                break
        assert isinstance(outcomes[-1], StreamBehind), f"{outcomes}: the server took it all, or was not waited for"
        assert live.viewer.process.pid == server and live.recoveries == 0, "waited for, not restarted"
        reader.close()
        assert flush_live_stream(stream, live) is None, "what the stream held went once the viewer left"
        live.confirm()

        group = subprocess.run(["pgrep", "-g", str(server)], capture_output=True, text=True).stdout.split()
        native = [int(pid) for pid in group if "rerun_cli" in command_line(int(pid))]
        assert native, "the native rerun server under its console script"
        for pid in native:
            os.kill(pid, signal.SIGSTOP)  # hung: it answers nothing
        try:
            assert not live.held_back()
        finally:
            for pid in native:
                os.kill(pid, signal.SIGCONT)
        assert live.held_back(), "running again, it answers"
        monkeypatch.setattr(live_module, "LIVE_BEHIND_LIMIT_SECS", 0.0)
        assert not live.held_back(), "held back longer than the limit: restarted"
        stream.disconnect()
    finally:
        live.stop()


def test_a_grid_whose_rerun_server_is_held_back_ends_within_a_flush_s_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The grid's view ends with a flush of its live stream and rerun's ``disconnect``, which
    waits for as long as the server takes no data, even after a flush that went through: with a
    page holding the server back, the grid's end waits a flush's time at most, and grid.rrd has
    every look."""
    from ppg_viz.experiments.grid_live import GridView
    from ppg_viz.rerun import live as live_module
    from ppg_viz.rerun import streams
    from ppg_viz.rerun.live import LiveView
    from ppg_viz.rerun.viewer import RerunWebViewer

    from .grid_folders import ENV, grid_rrd_contents, one_running_run, progress_row

    for module in (live_module, streams):
        monkeypatch.setattr(module, "LIVE_FLUSH_SECS", 2.0)
    grid_dir, spec, key, progress, manifest = one_running_run(tmp_path)
    grpc, web = (int(port) for port in port_flags("--port", "--web-port")[1::2])
    live = LiveView(RerunWebViewer.start(grpc_port=grpc, web_port=web), grid_dir / "grid.rrd")
    view = GridView(grid_dir, spec.run_keys(), live=live)
    reader = a_viewer_that_reads_nothing(grpc)
    try:
        view.update(manifest, {key.name: 1})
        _flood = flood_until_held_back(live.grpc_url)  # open to the test's end: dropped, it waits for the server
        with open(progress, "a") as handle:
            handle.write(progress_row(1))
        view.update(manifest, {key.name: 1})
        started = time.monotonic()
        view.close()
        took = time.monotonic() - started
        assert took < 2.0 + 2.0 + 5.0, f"the grid's end took {took:.1f} s: it waited on the held-back server"
        assert view.live_recording is None and live.recoveries == 0
        rows = grid_rrd_contents(grid_dir / "grid.rrd")[f"runs/{ENV}/ppo/s1/return"]
        assert [row["epoch"] for row in rows if "value" in row] == [0, 1], "grid.rrd has every look"
        said = [line for line in capsys.readouterr().err.splitlines() if "grid's end" in line]
        assert len(said) <= 1 and all(line.startswith("ppg-viz: ") for line in said)
    finally:
        reader.close()
        live.stop()


def test_a_run_whose_rerun_server_is_held_back_ends_on_time_and_closes_run_rrd(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rerun's ``disconnect`` waits for as long as the server takes no data: a run ending while
    a page holds its server back must not wait on it (before, the recorder's end stayed in it and
    the run's end waited 30 s and then 5 minutes for it, run.rrd neither closed nor compacted)."""
    import threading

    from ppg_core.config import TrainConfig
    from ppg_core.records import QueuedObserver
    from ppg_core.trainer import Trainer
    from ppg_viz.rerun import live as live_module
    from ppg_viz.rerun.live import LiveView
    from ppg_viz.rerun.recorder import RerunRecorder
    from ppg_viz.rerun.rrd import check_rrd
    from ppg_viz.rerun.viewer import RerunWebViewer

    monkeypatch.setattr(live_module, "LIVE_FLUSH_SECS", 2.0)
    grpc, web = (int(port) for port in port_flags("--port", "--web-port")[1::2])
    run_dir = tmp_path / "run"
    live = LiveView(RerunWebViewer.start(grpc_port=grpc, web_port=web), run_dir / "run.rrd")
    reader = a_viewer_that_reads_nothing(grpc)
    try:
        _flood = flood_until_held_back(live.grpc_url)  # open to the test's end: dropped, it waits for the server
        recorder = RerunRecorder(run_dir / "run.rrd", live=live)
        config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=2, steps_per_epoch=200, num_envs=2,
                             num_workers=1, max_iterations=3, value_iterations=2, robot_every=0)  # fmt: skip
        trainer = Trainer(config, run_dir=run_dir, observers=[QueuedObserver(recorder)])
        thread = threading.Thread(target=trainer.run)
        started = time.monotonic()
        thread.start()
        thread.join(timeout=120)
        assert not thread.is_alive(), "the run's end waited on the held-back live stream"
        assert time.monotonic() - started < 60
        assert recorder.recording is None, "the recorder's end did not get to close run.rrd"
        assert not check_rrd(run_dir / "run.rrd").truncated
        assert live.recoveries == 0 and live.viewer.process.poll() is None, "held back: waited for, not restarted"
    finally:
        reader.close()
        live.stop()
