"""`ppg-viz train` when one of its parts is killed for real: the run stops cleanly or goes on, and says so once.

The parts: an env worker, the rerun server, the robot render process (SIGKILL), the trainer
itself stalled (SIGSTOP, 45 s, then SIGCONT), and every browser tab closed (a real Chromium).
What a rerun server holds is read back by a real client of it, ``rerun --save FILE URL``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from .conftest import port_flags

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


def children(pid: int) -> list[int]:
    """The processes ``pid`` started (Linux: /proc/<pid>/task/*/children)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(child) for child in (task / "children").read_text().split()]
    return found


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
        workers = [pid for pid in children(process.pid) if "multiprocessing.spawn" in command_line(pid)]
        assert len(workers) == 2, [command_line(pid) for pid in children(process.pid)]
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
    from ppg_viz.rerun.viewer import rerun_executable

    client = subprocess.Popen(
        [rerun_executable(), "--save", str(save_to), grpc_url],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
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
        (server,) = [pid for pid in children(process.pid) if "--serve-web" in command_line(pid)]
        ports = ports_of(server)
        os.killpg(server, signal.SIGKILL)  # the console script and the native server under it
        wait_until(lambda: "training done" in (tmp_path / "stdout.txt").read_text(), "end of training", process, 120)
        servers = lambda: [pid for pid in children(process.pid) if "--serve-web" in command_line(pid)]  # noqa: E731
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
        (server,) = [pid for pid in children(process.pid) if "--serve-web" in command_line(pid)]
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
        niced = lambda: [pid for pid in children(process.pid) if niceness(pid) == 19]  # noqa: E731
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


@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="Debian's chromium is not installed (make test installs it)"
)
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/test_browser.py)
def test_the_live_view_draws_the_plane_and_closing_every_tab_leaves_training_running(tmp_path: Path) -> None:
    """One training run, one Chromium (each costs a minute or more on 2 cores): the live view
    draws the current plane while training goes on; the control room opens beside it; then every
    tab closes and training goes on, saying nothing of a lost view."""
    from tests.test_browser import URL, assert_shows_the_plane, screenshot_of_viewer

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
    from tests.test_browser import class_pixels

    deadline = time.monotonic() + timeout_secs
    while True:
        page.wait_for_timeout(2_000)
        image = np.asarray(Image.open(BytesIO(page.screenshot(path=str(screenshot)))).convert("RGB"))
        quadrants = (PointClass.Q1, PointClass.Q2, PointClass.Q3, PointClass.Q4)
        seen = {int(class_id): int(class_pixels(image, class_id).sum()) for class_id in quadrants}
        if all(count >= 20 for count in seen.values()) or time.monotonic() > deadline:
            return seen


@pytest.mark.slow  # 3 minutes: a 45 s stall and two software-rendered pages
@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="Debian's chromium is not installed (make test installs it)"
)
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/test_browser.py)
def test_after_a_stall_the_live_plane_keeps_its_class_colours_in_chromium(tmp_path: Path) -> None:
    """Stopped 45 s, the trainer's stream is dropped by the server and re-connects; the page left
    open, and a page opened after, draw the four classes in their own colours as before (with
    the fixed parts sent again, rerun drew them in its default palette)."""
    from playwright.sync_api import sync_playwright

    from tests.test_browser import CHROMIUM_FLAGS, URL

    fast = list(FAST)
    fast[fast.index("--num-workers") + 1] = "1"
    fast[fast.index("--steps-per-epoch") + 1] = "2000"
    process = start_logged(tmp_path, "--epochs", "1000", "--out", str(tmp_path / "run"), *live_ports(), fast=fast)
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"

    try:
        wait_until(lambda: URL.search(stdout.read_text()) is not None, "the live view's address", process, 90)
        url = URL.search(stdout.read_text()).group(1)  # type: ignore[union-attr]
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=180_000)
            before = class_colours(page, tmp_path / "before.png")
            os.kill(process.pid, signal.SIGSTOP)  # the trainer only: the rerun server goes on and drops it
            time.sleep(45)
            os.kill(process.pid, signal.SIGCONT)
            wait_until(lambda: "live view re-connected" in stderr.read_text(), "the re-connection", process, 120)
            after = class_colours(page, tmp_path / "after.png")
            late = browser.new_page(viewport={"width": 1600, "height": 900})
            late.goto(url)
            late.wait_for_selector("canvas", timeout=180_000)
            opened_after = class_colours(late, tmp_path / "opened_after.png")
            browser.close()
    finally:
        os.kill(process.pid, signal.SIGCONT)
        os.killpg(process.pid, signal.SIGKILL)  # its rerun servers end with it (their guard sees its pipe close)
    for name, seen in (("before", before), ("after the stall", after), ("opened after it", opened_after)):
        assert all(count >= 20 for count in seen.values()), f"{name}: pixels per class colour {seen}"


@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="Debian's chromium is not installed (make test installs it)"
)
@pytest.mark.xdist_group("browser")  # one Chromium at a time (tests/test_browser.py)
def test_a_page_left_open_reloads_by_itself_when_its_rerun_server_is_restarted(tmp_path: Path) -> None:
    """The rerun server is killed mid-run; ppg-viz restarts it on its ports with the run so far.
    rerun's page does not re-connect by itself: ppg-viz's page script sees the new server and
    reloads, and the page draws the four classes in their own colours, as when first opened."""
    from playwright.sync_api import sync_playwright

    from tests.test_browser import CHROMIUM_FLAGS, URL

    fast = list(FAST)
    fast[fast.index("--num-workers") + 1] = "1"
    fast[fast.index("--steps-per-epoch") + 1] = "2000"
    process = start_logged(tmp_path, "--epochs", "1000", "--out", str(tmp_path / "run"), *live_ports(), fast=fast)
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"

    try:
        wait_until(lambda: URL.search(stdout.read_text()) is not None, "the live view's address", process, 90)
        url = URL.search(stdout.read_text()).group(1)  # type: ignore[union-attr]
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=180_000)
            before = class_colours(page, tmp_path / "before.png")
            page.evaluate("window.__opened_before_the_restart = true")  # a reload clears it
            (server,) = [pid for pid in children(process.pid) if "--serve-web" in command_line(pid)]
            os.killpg(server, signal.SIGKILL)
            wait_until(lambda: "live view lost" in stderr.read_text(), "the restart", process, 60)
            # Polled every second, not at each frame: a page behind a live stream draws few of them.
            page.wait_for_function("window.__opened_before_the_restart === undefined", polling=1000, timeout=150_000)
            page.wait_for_selector("canvas", timeout=180_000)
            after = class_colours(page, tmp_path / "after_the_restart.png")
            note = page.locator("#ppg-viz-note").count()
            browser.close()
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # its rerun servers end with it (their guard sees its pipe close)
    for name, seen in (("before", before), ("after the restart", after)):
        assert all(count >= 20 for count in seen.values()), f"{name}: pixels per class colour {seen}"
    assert note == 0, "the page says its server does not answer, though the restarted one does"
