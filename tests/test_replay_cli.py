"""`ppg-viz replay` with bad input, and ports already taken."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from ppg_viz.rerun.rrd import check_rrd
from ppg_viz.rerun.viewer import RerunWebViewer
from ppg_viz.serving import loopback_warning, port_is_free

from .conftest import free_ports


def ppg_viz(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ppg_viz.cli", *args], capture_output=True, text=True, timeout=120)


def one_line_exit_2(result: subprocess.CompletedProcess[str], fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ppg-viz: error: ") and fragment in lines[0], result.stderr


def test_missing_empty_and_foreign_files(tmp_path: Path) -> None:
    one_line_exit_2(ppg_viz("replay", str(tmp_path / "nope.rrd"), "--no-open"), "no such file")
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    one_line_exit_2(ppg_viz("replay", str(empty), "--no-open"), "is empty")
    foreign = tmp_path / "notes.rrd"
    foreign.write_text("just some text")
    one_line_exit_2(ppg_viz("replay", str(foreign), "--no-open"), "not a rerun .rrd")
    one_line_exit_2(ppg_viz("replay", str(tmp_path), "--no-open"), "is a folder")
    assert foreign.read_text() == "just some text"


def test_truncated_file_replays_what_it_can_and_says_what_was_cut(tmp_path: Path) -> None:
    run = tmp_path / "run"
    done = ppg_viz("train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "2", "--steps-per-epoch", "400", "--num-envs", "2",
                   "--no-viewer", "--no-robot", "--out", str(run))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert not check_rrd(run / "run.rrd").truncated, "a closed file is whole"
    data = (run / "run.rrd").read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) * 2 // 3])
    grpc_port, web_port = free_ports(2)
    result = ppg_viz(
        "replay", str(cut), "--no-open", "--serve-secs", "1", "--port", str(grpc_port), "--web-port", str(web_port)
    )
    assert result.returncode == 0, result.stderr
    assert "is cut after" in result.stderr and "replaying those" in result.stderr
    assert f"http://127.0.0.1:{web_port}/" in result.stdout


def test_taken_port_moves_to_the_next_free_one() -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        taken = blocker.getsockname()[1]
        with RerunWebViewer.start(grpc_port=taken, web_port=taken + 1) as viewer:
            assert viewer.grpc_port != taken and viewer.grpc_port > taken
            assert not port_is_free("127.0.0.1", viewer.web_port)
            assert viewer.url.startswith(
                f"http://127.0.0.1:{viewer.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{viewer.grpc_port}"
            )
        assert port_is_free("127.0.0.1", viewer.web_port), "the port is freed on stop"


def test_two_viewers_started_at_once_on_the_same_ports_each_get_their_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two ppg-viz started at the same moment find the same ports free; the one that binds
    second moves on to the next free ones, and each viewer is its own server. Before, the
    second stopped with "could not serve the viewer's page: address already in use", or, when
    only rerun's own bind lost the race, with "the rerun viewer did not start"."""
    import threading

    from ppg_viz.rerun import viewer as viewer_module

    grpc_port, web_port = free_ports(2)
    viewers: list[RerunWebViewer] = []
    failures: list[Exception] = []

    def start() -> None:
        try:
            viewers.append(RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port))
        except Exception as error:  # collected, asserted on below
            failures.append(error)

    threads = [threading.Thread(target=start) for _ in range(2)]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=90)
        assert not failures, failures
        assert len({viewer.grpc_port for viewer in viewers}) == 2 and len({viewer.web_port for viewer in viewers}) == 2
        assert all(viewer.process.poll() is None and viewer._listens() for viewer in viewers)
    finally:
        for viewer in viewers:
            viewer.stop()

    # rerun's own bind losing the race: another program binds the gRPC port just after it was found free.
    with socket.socket() as racer:
        racer.bind(("127.0.0.1", grpc_port))
        racer.listen()
        checked: list[int] = []
        real_check = viewer_module.next_free_port

        def checked_before_the_racer_bound(host: str, start: int, **keywords: object) -> int:
            checked.append(start)
            return start if len(checked) == 1 else real_check(host, start, **keywords)  # type: ignore[arg-type]

        monkeypatch.setattr(viewer_module, "next_free_port", checked_before_the_racer_bound)
        with RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port) as viewer:
            assert viewer.grpc_port > grpc_port and viewer.process.poll() is None and viewer._listens()


def test_binding_beyond_loopback_warns() -> None:
    assert loopback_warning("127.0.0.1") is None
    warning = loopback_warning("0.0.0.0")
    assert warning is not None and "anyone who can reach" in warning


@pytest.mark.skipif(
    shutil.which("rerun") is None and not Path(sys.executable).with_name("rerun").exists(), reason="no rerun CLI"
)
def test_the_stock_rerun_cli_reads_our_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert ppg_viz("train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "1", "--steps-per-epoch", "400", "--num-envs", "2",
                   "--no-viewer", "--no-robot", "--out", str(run)).returncode == 0  # fmt: skip
    rerun = str(Path(sys.executable).with_name("rerun"))
    result = subprocess.run([rerun, "rrd", "stats", str(run / "run.rrd")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_the_page_is_rerun_s_own_with_the_reconnect_script_and_a_status() -> None:
    """ppg-viz serves the viewer's page from rerun's own page server: every file as rerun serves
    it, the index page with the script that reloads it when the server behind it is restarted."""
    import json
    import urllib.request

    from ppg_viz.rerun.page import RECONNECT_SCRIPT, STATUS_PATH

    grpc_port, web_port = free_ports(2)
    with RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port) as viewer:
        ours, theirs = f"http://127.0.0.1:{viewer.web_port}", f"http://127.0.0.1:{viewer.viewer_port}"
        page = urllib.request.urlopen(f"{ours}/", timeout=30).read()
        assert RECONNECT_SCRIPT.encode() in page
        assert page.replace(RECONNECT_SCRIPT.encode(), b"") == urllib.request.urlopen(f"{theirs}/", timeout=30).read()
        for name in ("re_viewer.js", "re_viewer_bg.wasm"):
            assert urllib.request.urlopen(f"{ours}/{name}", timeout=60).read() == urllib.request.urlopen(
                f"{theirs}/{name}", timeout=60
            ).read(), name
        status = json.loads(urllib.request.urlopen(f"{ours}{STATUS_PATH}", timeout=30).read())
        assert status == {"server": viewer.page.server_id if viewer.page else None}
        with RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port) as other:
            assert other.page is not None and other.page.server_id != status["server"], "each server its own id"
    assert port_is_free("127.0.0.1", viewer.web_port) and port_is_free("127.0.0.1", viewer.viewer_port)


def test_a_browser_gone_mid_answer_is_no_traceback_and_other_failures_are_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """While the trainer is stopped (SIGSTOP) the page's looks at the status are given up; answered
    when it continues, to closed sockets, each printed a traceback (seen in the stall test)."""
    from ppg_viz.rerun.page import page_server_error

    for gone in (BrokenPipeError(32, "Broken pipe"), ConnectionResetError(104, "Connection reset by peer")):
        page_server_error(gone, ("127.0.0.1", 50000))
    assert capsys.readouterr().err == ""
    page_server_error(ValueError("bad request line"), ("127.0.0.1", 50000))
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ppg-viz: ") and "bad request line" in lines[0]


def test_the_page_serves_a_replay_s_files_whole_and_says_what_it_cannot(tmp_path: Path) -> None:
    """A replay's files are fetched from the page: byte for byte; a name it does not serve is a 404,
    a served file gone from its folder a 500, each with one line saying which."""
    import urllib.error
    import urllib.request

    from ppg_viz.rerun.page import FILES_PATH, ViewerPage

    kept, gone = tmp_path / "run.rrd", tmp_path / "gone.rrd"
    kept.write_bytes(bytes(range(256)) * 5000)
    (port,) = free_ports(1)
    page = ViewerPage("127.0.0.1", port, "127.0.0.1", 1, {"0/run.rrd": kept, "1/run.rrd": gone}).start()
    try:
        base = f"http://127.0.0.1:{port}{FILES_PATH}"
        assert urllib.request.urlopen(f"{base}0/run.rrd", timeout=30).read() == kept.read_bytes()
        for name, status in (("2/run.rrd", 404), ("1/run.rrd", 500)):
            with pytest.raises(urllib.error.HTTPError) as answer:
                urllib.request.urlopen(f"{base}{name}", timeout=30)
            body = answer.value.read().decode()
            assert answer.value.code == status and body.startswith("ppg-viz: ") and body.count("\n") == 1, body
            assert name in body
    finally:
        page.stop()
