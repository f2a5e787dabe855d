"""What every serving command shares: free ports, the loopback warning, the browser, the serve
options, and the one way a command ends.

Every command ends through :func:`serve_until_done` (or :func:`stop_all` directly): SIGTERM and
Ctrl-C become a ``KeyboardInterrupt``, ``--serve-secs`` ends the wait, and then every server the
command started is stopped, newest first, under one deadline (a hung clean-up still ends the
process, with the command's exit code). A server's ``stop()`` returns only when its worker
threads have ended: a worker still inside torch or rerun's reader when the interpreter exits is
torn down mid-call, which C++ answers with ``std::terminate`` (exit code 134).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import webbrowser
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import FrameType
from typing import NoReturn, Protocol

from .exit_codes import EXIT_BAD_INPUT, EXIT_OK

LOOPBACK = ("127.0.0.1", "localhost", "::1")
CLEAN_UP_SECS = 30.0
"""How long stopping the servers may take before the process exits anyway."""


class ServeError(RuntimeError):
    """A server could not start; the message says why and what to do."""


@dataclass(frozen=True)
class ServeOptions:
    """How a command serves its pages (every serving command takes these flags)."""

    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback lets anyone who can reach the port watch."""
    open: bool = True
    """Open a browser on the page when the machine has one (--no-open not to)."""
    serve_secs: float | None = None
    """Stop after serving this many seconds (default: until Ctrl-C; a finished training run
    keeps its view until Ctrl-C only on a terminal)."""


class Server(Protocol):
    def stop(self) -> None: ...


def stop_process_group(process: subprocess.Popen[str], grace_secs: float = 30.0) -> None:
    """SIGTERM to a started command's process group (its rerun server too), SIGKILL if it is not
    gone in ``grace_secs`` (for scripts and tests that start ``ppg-viz`` with ``start_new_session``)."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=grace_secs)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def port_is_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def wait_for_port_free(host: str, port: int, timeout_secs: float = 5.0) -> bool:
    """True once nothing listens on ``port`` (servers may take a moment to let go)."""
    deadline = time.monotonic() + timeout_secs
    while time.monotonic() < deadline:
        if port_is_free(host, port):
            return True
        time.sleep(0.05)
    return False


def next_free_port(host: str, start: int, *, avoid: tuple[int, ...] = (), tries: int = 200) -> int:
    """``start`` if it is free, else the next free port above it."""
    for port in range(start, min(start + tries, 65536)):
        if port not in avoid and port_is_free(host, port):
            return port
    raise ServeError(f"no free port in {start}..{start + tries - 1} on {host}: pass another --port")


def url_host_of(host: str) -> str:
    """The host a browser on this machine opens for a server bound to ``host`` (a wildcard bind is reached on loopback)."""
    return "127.0.0.1" if host in ("0.0.0.0", "127.0.0.1", "localhost") else host


def loopback_warning(host: str) -> str | None:
    if host in LOOPBACK:
        return None
    return f"warning: --host {host} is not loopback: anyone who can reach ports on this machine can watch the run"


def open_in_browser(url: str) -> bool:
    """Open ``url`` if this machine has a display and a browser; True if one was opened."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform == "darwin"):
        return False
    try:
        return webbrowser.open(url)
    except webbrowser.Error:
        return False


def announce(what: str, url: str, *, open_browser: bool, moved: str | None = None) -> None:
    """Print a page's address (and a port that moved), and open a browser if asked."""
    if moved:
        print(moved)
    print(f"{what}: {url}", flush=True)
    if open_browser:
        open_in_browser(url)


def fail(message: str) -> NoReturn:
    """Bad input: one line on stderr naming the problem and the fix, and exit code 2."""
    print(f"ppg-viz: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def exit_within(seconds: float, code: int) -> None:
    """Make sure the process ends ``seconds`` from now even if a clean-up step hangs."""

    def give_up() -> None:
        print(f"ppg-viz: clean-up took over {seconds:.0f} s; exiting", file=sys.stderr, flush=True)
        os._exit(code)

    timer = threading.Timer(seconds, give_up)
    timer.daemon = True
    timer.start()


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGTERM as well as Ctrl-C raise ``KeyboardInterrupt`` inside the block."""
    previous = signal.signal(signal.SIGTERM, _interrupt), signal.signal(signal.SIGINT, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])


def stop_all(servers: list[Server], code: int) -> None:
    """Stop ``servers`` newest first; Ctrl-C meanwhile is ignored, and a hang ends the process."""
    exit_within(CLEAN_UP_SECS, code)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    for server in reversed(servers):
        server.stop()


def wait_served(serve_secs: float | None, alive: Callable[[], bool] = lambda: True) -> None:
    """Block for ``serve_secs`` (None: until interrupted or ``alive()`` turns false)."""
    deadline = math.inf if serve_secs is None else time.monotonic() + serve_secs
    while alive() and (remaining := deadline - time.monotonic()) > 0:
        time.sleep(min(0.5, remaining))


def serve_until_done(servers: list[Server], serve_secs: float | None, alive: Callable[[], bool] = lambda: True) -> int:
    """Serve until Ctrl-C, SIGTERM, ``serve_secs`` or a server's end, then stop every server; 0."""
    with contextlib.suppress(KeyboardInterrupt), interruptible():
        wait_served(serve_secs, alive)
    stop_all(servers, EXIT_OK)
    return EXIT_OK
