"""Serving rerun's web viewer (``rerun --serve-web``) on loopback, live or for saved files.

rerun's Python ``serve_grpc``/``serve_web_viewer`` bind every interface and take no bind
address; the ``rerun`` CLI does, so we run it as a child process in its own process group
(it wraps a native binary: stopping the group stops both).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import psutil

from ..serving import ServeError, next_free_port, open_in_browser, port_is_free, url_host_of
from .page import FILES_PATH, ViewerPage

DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
SERVER_MEMORY_LIMIT = "2GB"
"""The web viewer keeps about 2.3 GB at most whatever its limit says; the server buffer for
late-joining browsers is kept below that."""


class ViewerError(ServeError):
    """The viewer could not start; the message says why and what to do."""


class _PortTaken(Exception):
    """A port found free was taken before this server bound it: start again above these."""

    def __init__(self, grpc_port: int, web_port: int) -> None:
        super().__init__(f"ports {grpc_port}/{web_port} taken")
        self.grpc_port, self.web_port = grpc_port, web_port


START_TRIES = 5
"""Starts tried, each on the ports above the last, before the viewer gives up (:meth:`RerunWebViewer.start`)."""


def rerun_executable() -> str:
    """The ``rerun`` console script next to this Python (the venv's), else on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("the rerun CLI is not installed: pip install rerun-sdk (make setup does)")
    return found


_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))
"""Asks this machine's servers directly, whatever proxy the environment names (``http_proxy``)."""

_GUARD = """
exec 3<&0 </dev/null
"$@" &
server=$!
{ read -r _ <&3; kill -TERM 0; } &
guard=$!
wait "$server"
code=$?
kill "$guard" 2>/dev/null
exit "$code"
"""
"""The leader of a server's process group: runs the server, and stops the whole group when its
stdin (a pipe only the starting process holds) reaches its end; exits with the server's code."""


def _group_alive(group: int, leader: subprocess.Popen[bytes]) -> bool:
    leader.poll()  # reap the leader so that it does not linger as a zombie
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class RerunWebViewer:
    """A running ``rerun --serve-web``: a gRPC server (``grpc_port``), and the web viewer page
    (``web_port``), served by :class:`ppg_viz.rerun.page.ViewerPage` from rerun's own page server
    (``viewer_port``) so that an open page re-connects when this server is restarted."""

    host: str
    grpc_port: int
    web_port: int
    process: subprocess.Popen[bytes]
    viewer_port: int = 0
    page: ViewerPage | None = None
    page_files: list[str] = field(default_factory=list)
    """Names of the files the page serves for the viewer to fetch (a replay), in order."""
    files: list[Path] = field(default_factory=list)
    log: IO[bytes] | None = None
    memory_limit: str = SERVER_MEMORY_LIMIT
    """What the server may buffer for viewers that connect later (``--server-memory-limit``)."""

    @property
    def grpc_url(self) -> str:
        """Where an SDK sends a live recording."""
        return f"rerun+http://{self._url_host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page to open in a browser: the viewer of the gRPC server's stream, or of the page's files."""
        page = f"http://{self._url_host}:{self.web_port}"
        sources = [f"{page}{FILES_PATH}{urllib.parse.quote(name)}" for name in self.page_files] or [self.grpc_url]
        return f"{page}/?" + "&".join(f"url={urllib.parse.quote(source, safe='')}" for source in sources)

    @property
    def _url_host(self) -> str:
        return url_host_of(self.host)

    @classmethod
    def start(
        cls,
        *,
        host: str = "127.0.0.1",
        grpc_port: int = DEFAULT_GRPC_PORT,
        web_port: int = DEFAULT_WEB_PORT,
        files: list[Path] | None = None,
        page_files: list[Path] | None = None,
        memory_limit: str = SERVER_MEMORY_LIMIT,
        startup_timeout_secs: float = 30.0,
    ) -> RerunWebViewer:
        """Start on the given ports, or the next free ones above them.

        ``files`` are loaded into the gRPC server (a live view's run so far: the stream goes on
        from there); ``page_files`` are served by the page for the viewer to fetch (a replay).
        A port found free but taken before this server bound it (two ppg-viz started at once
        pick the same free ports) is given up for the next ones, up to :data:`START_TRIES` times.
        """
        grpc_from, web_from = grpc_port, web_port
        for _ in range(START_TRIES):
            try:
                return cls._start_once(host, grpc_from, web_from, files, page_files, memory_limit, startup_timeout_secs)
            except _PortTaken as taken:
                grpc_from, web_from = taken.grpc_port + 1, taken.web_port + 1
        raise ViewerError(
            f"the ports the viewer picked from {grpc_port}/{web_port} up were taken by others as it started, "
            f"{START_TRIES} times: pass other --port and --web-port"
        )

    @classmethod
    def _start_once(
        cls,
        host: str,
        grpc_port: int,
        web_port: int,
        files: list[Path] | None,
        page_files: list[Path] | None,
        memory_limit: str,
        startup_timeout_secs: float,
    ) -> RerunWebViewer:
        grpc_port = next_free_port(host, grpc_port)
        web_port = next_free_port(host, web_port, avoid=(grpc_port,))
        viewer_port = next_free_port(host, web_port + 100, avoid=(grpc_port,))
        try:
            # By index and name (two runs' files are both run.rrd); the name keeps its .rrd, which the viewer reads.
            served = {f"{index}/{path.name}": path for index, path in enumerate(page_files or [])}
            page = ViewerPage(host, web_port, url_host_of(host), viewer_port, served).start()
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                raise _PortTaken(grpc_port, web_port) from None
            raise ViewerError(f"could not serve the viewer's page on {host}:{web_port}: {error}") from None
        command = [
            rerun_executable(),
            "--serve-web",
            "--bind",
            host,
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(viewer_port),
            "--server-memory-limit",
            memory_limit,
            *[str(path) for path in files or []],
        ]
        # Its log goes to a file, never a pipe nobody reads (a full pipe would stall it).
        log = tempfile.TemporaryFile()  # noqa: SIM115  (owned by the viewer, closed in stop())
        # The server's process group is led by a shell that ends the group when this process
        # ends, however it ends (SIGKILL too): the kernel closes the pipe on the shell's stdin.
        try:
            process = subprocess.Popen(
                ["sh", "-c", _GUARD, "ppg-viz-rerun-guard", *command],
                stdin=subprocess.PIPE, stdout=log, stderr=log, start_new_session=True,
            )  # fmt: skip
        except OSError:
            page.stop()
            raise
        viewer = cls(
            host, grpc_port, web_port, process, viewer_port, page, list(served), list(files or []), log, memory_limit
        )
        try:
            viewer._wait_until_listening(startup_timeout_secs)
        except (ViewerError, _PortTaken):
            viewer.stop()
            raise
        return viewer

    def _wait_until_listening(self, timeout_secs: float) -> None:
        deadline = time.monotonic() + timeout_secs
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                error = self.log_text().strip()
                if "address already in use" in error.lower():  # rerun's words for EADDRINUSE, on any OS
                    raise _PortTaken(self.grpc_port, self.web_port)
                last = error.splitlines()[-1] if error else f"exit code {self.process.returncode}"
                raise ViewerError(f"the rerun viewer did not start: {last}")
            if self._listens():
                return
            time.sleep(0.1)
        self.stop()
        raise ViewerError(f"the rerun viewer did not listen within {timeout_secs:.0f} s")

    def _listens(self) -> bool:
        """Whether this server's own processes listen on its gRPC and page ports: another
        program's server on them (one started at the same moment, that picked the same free
        ports) does not count. Where the system does not say who listens, that they are taken."""
        ports = {self.grpc_port, self.viewer_port}
        try:
            leader = psutil.Process(self.process.pid)
            members = [leader, *leader.children(recursive=True)]
            listening = set()
            for member in members:
                with contextlib.suppress(psutil.NoSuchProcess):
                    listening |= {c.laddr.port for c in member.net_connections("tcp") if c.status == psutil.CONN_LISTEN}
        except psutil.NoSuchProcess:
            return False
        except psutil.AccessDenied:
            return not any(port_is_free(self.host, port) for port in ports)
        return ports <= listening

    def answers(self, timeout_secs: float = 2.0) -> bool:
        """Whether the server's process answers a request for the viewer's page within
        ``timeout_secs``. A server that takes no data on its gRPC port may still answer: rerun's
        server waits for its slowest viewer (a page loading the run so far); a hung one (stopped,
        deadlocked) answers nothing."""
        if self.process.poll() is not None:
            return False
        try:
            with _DIRECT.open(f"http://{self._url_host}:{self.viewer_port}/", timeout=timeout_secs):
                return True
        except urllib.error.HTTPError:
            return True  # it answered, if not with the page
        except (OSError, ValueError):
            return False

    def open_browser(self) -> bool:
        return open_in_browser(self.url)

    def stop(self) -> None:
        """Stop the whole process group (the console script and the native viewer under it)
        and wait until every member is gone, so the ports are free when this returns."""
        if self.page is not None:
            self.page.stop()
            self.page = None
        group = self.process.pid
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, signal.SIGTERM)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and _group_alive(group, self.process):
            time.sleep(0.05)
        if _group_alive(group, self.process):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(group, signal.SIGKILL)
            while _group_alive(group, self.process):
                time.sleep(0.05)
        if self.process.stdin is not None:
            self.process.stdin.close()
        if self.log is not None:
            self.log.close()
            self.log = None

    def log_text(self) -> str:
        """What the viewer process printed so far."""
        if self.log is None:
            return ""
        self.log.seek(0)
        return self.log.read().decode(errors="replace")

    def __enter__(self) -> RerunWebViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
