"""The web page of a rerun viewer that ppg-viz serves: rerun's own page, plus a note that
re-connects it.

rerun's web viewer does not re-open its data source when the gRPC server behind it is
restarted (0.41: the page keeps what it had, logs ``Data source failed: network error`` and
turns its notification bell red). ppg-viz restarts a live view's server when it dies or
hangs (:class:`ppg_viz.rerun.live.LiveView`), and the restarted server holds the whole run,
so a page that reloads then looks exactly like a page opened for the first time.

So the page a user opens is served here: every request is passed to rerun's own web viewer
server (on a loopback port of its own), and its index page gets a small script that asks
``/ppg-viz/status`` every 2 s which server this is. When the answer names a new server the
page reloads; while nothing answers it says so on the page, on a line over the viewer. The
server is a thread of the process that started the viewer (the trainer, for a live view).
"""

from __future__ import annotations

import contextlib
import http.client
import http.server
import json
import os
import shutil
import socket
import sys
import threading
import urllib.parse
import uuid
from dataclasses import dataclass, field
from pathlib import Path

STATUS_PATH = "/ppg-viz/status"
FILES_PATH = "/ppg-viz/files/"
"""Where the page serves the .rrd files a replay opens: the viewer fetches them as plain files,
which it takes in about two thirds of the time it takes the same file streamed by rerun's
gRPC server (docs/benchmarks.md, replay load time)."""
LOOK_EVERY_MS = 2000

RECONNECT_SCRIPT = f"""
<script>
// ppg-viz: reload this page when its rerun server was restarted (rerun's viewer does not
// re-connect by itself; the new server holds the whole run), and say so while none answers.
// The asking runs in a worker: a busy viewer (software-rendered, behind a live stream) can
// hold the page's own thread for seconds at a time.
(() => {{
  const asker = `
    let server = null, missed = 0;
    async function look() {{
      try {{
        const answer = await fetch("${{location.origin}}{STATUS_PATH}", {{ cache: "no-store", signal: AbortSignal.timeout(4000) }});
        const status = await answer.json();
        if (server !== null && status.server !== server) {{ postMessage("reload"); return; }}
        server = status.server; missed = 0; postMessage("answered");
      }} catch (error) {{
        missed += 1;
        if (missed >= 2) postMessage("silent");
      }}
      setTimeout(look, {LOOK_EVERY_MS});
    }}
    look();`;
  let note = null;
  function say(text) {{
    if (text === null) {{ if (note) {{ note.remove(); note = null; }} return; }}
    if (!note) {{
      note = document.createElement("div");
      note.id = "ppg-viz-note";
      note.style.cssText = "position:fixed;top:0;left:0;right:0;z-index:1000;padding:6px 12px;" +
        "background:#fff3cd;color:#222;font:14px sans-serif;border-bottom:1px solid #c9a227";
      document.body.appendChild(note);
    }}
    note.textContent = text;
  }}
  const worker = new Worker(URL.createObjectURL(new Blob([asker], {{ type: "text/javascript" }})));
  worker.onmessage = (message) => {{
    if (message.data === "reload") location.reload();
    else if (message.data === "answered") say(null);
    else say("ppg-viz does not answer: training is paused by the system, has ended, or its rerun server " +
      "is being restarted. The view shows what arrived so far; this page reloads by itself when a " +
      "restarted server is back (run.rrd keeps everything: ppg-viz replay RUN/run.rrd).");
  }};
}})();
</script>
"""


def page_server_error(error: BaseException | None, client_address: tuple[str, int]) -> None:
    """What the page's server says when answering a request failed (socketserver prints a traceback).

    A browser that went away mid-answer is not an error: a page reloaded or closed, or a look at
    the status given up while the trainer was stopped (answered when it continues, to a closed
    socket). Anything else is one line."""
    if isinstance(error, ConnectionError):
        return
    print(f"ppg-viz: the live view's page server could not answer {client_address[0]}: {error!r}", file=sys.stderr)


_HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "te", "trailer", "upgrade", "content-length"}


def with_reconnect_script(index_html: bytes) -> bytes:
    """rerun's index page with :data:`RECONNECT_SCRIPT` before its ``</body>`` (at its end if none)."""
    script = RECONNECT_SCRIPT.encode()
    at = index_html.rfind(b"</body>")
    return index_html + script if at < 0 else index_html[:at] + script + index_html[at:]


@dataclass
class ViewerPage:
    """Serves rerun's web viewer (running on ``viewer_host:viewer_port``) on ``host:port``, with the
    re-connecting index page and ``/ppg-viz/status``."""

    host: str
    port: int
    viewer_host: str
    viewer_port: int
    files: dict[str, Path] = field(default_factory=dict)
    """File name -> path, served at :data:`FILES_PATH` + name."""
    server_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    """Which server this is: a page that sees a new id reloads."""
    _http: http.server.ThreadingHTTPServer | None = None
    _thread: threading.Thread | None = None

    def start(self) -> ViewerPage:
        """Bind ``host:port`` (raises OSError when taken) and serve on a daemon thread."""
        page = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # http.server's name
                page._answer(self, send_body=True)

            def do_HEAD(self) -> None:
                page._answer(self, send_body=False)

            def log_message(self, format: str, *args: object) -> None:  # quiet: no line per request
                pass

        class Server(http.server.ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True  # a restarted view re-binds its port at once

            def handle_error(self, request: object, client_address: tuple[str, int]) -> None:
                page_server_error(sys.exc_info()[1], client_address)

        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        Server.address_family = family
        self._http = Server((self.host, self.port), Handler)
        self._thread = threading.Thread(target=self._http.serve_forever, name="ppg-viz-viewer-page", daemon=True)
        self._thread.start()
        return self

    def _answer(self, request: http.server.BaseHTTPRequestHandler, *, send_body: bool) -> None:
        if request.path.split("?", 1)[0] == STATUS_PATH:
            body = json.dumps({"server": self.server_id}).encode()
            self._reply(
                request, 200, [("Content-Type", "application/json"), ("Cache-Control", "no-store")], body, send_body
            )
            return
        if request.path.startswith(FILES_PATH):
            name = urllib.parse.unquote(request.path[len(FILES_PATH) :].split("?", 1)[0])
            self._send_file(request, name, send_body)
            return
        viewer = http.client.HTTPConnection(self.viewer_host, self.viewer_port, timeout=30)
        try:
            viewer.request(request.command, request.path)
            answer = viewer.getresponse()
            headers = [(name, value) for name, value in answer.getheaders() if name.lower() not in _HOP_BY_HOP]
            if request.path.split("?", 1)[0] in ("/", "/index.html") and answer.status == 200:
                self._reply(request, 200, headers, with_reconnect_script(answer.read()), send_body)
                return
            request.send_response(answer.status)
            for name, value in headers:
                request.send_header(name, value)
            length = answer.getheader("Content-Length")
            if length is not None:
                request.send_header("Content-Length", length)
            request.end_headers()  # without a length, the connection's end ends the body (HTTP/1.0)
            while send_body and (block := answer.read(1 << 20)):
                request.wfile.write(block)
        except (OSError, http.client.HTTPException) as error:
            message = f"ppg-viz: rerun's web viewer ({self.viewer_host}:{self.viewer_port}) does not answer: {error}\n"
            with contextlib.suppress(OSError):  # the browser went away too
                self._reply(request, 502, [("Content-Type", "text/plain")], message.encode(), send_body)
        finally:
            viewer.close()

    def _send_file(self, request: http.server.BaseHTTPRequestHandler, name: str, send_body: bool) -> None:
        path = self.files.get(name)
        if path is None:
            self._reply(
                request, 404, [("Content-Type", "text/plain")], f"ppg-viz: no file {name}\n".encode(), send_body
            )
            return
        try:
            handle = open(path, "rb")  # noqa: SIM115  (closed below)
        except OSError as error:  # a replay's compacted copy gone from its temporary folder
            message = f"ppg-viz: cannot read {name}: {error.strerror}\n".encode()
            self._reply(request, 500, [("Content-Type", "text/plain")], message, send_body)
            return
        with handle, contextlib.suppress(ConnectionError):  # the browser went away
            request.send_response(200)
            request.send_header("Content-Type", "application/octet-stream")
            request.send_header("Content-Length", str(os.fstat(handle.fileno()).st_size))
            request.end_headers()
            if send_body:
                shutil.copyfileobj(handle, request.wfile, 1 << 20)

    @staticmethod
    def _reply(
        request: http.server.BaseHTTPRequestHandler,
        status: int,
        headers: list[tuple[str, str]],
        body: bytes,
        send_body: bool,
    ) -> None:
        request.send_response(status)
        for name, value in headers:
            request.send_header(name, value)
        request.send_header("Content-Length", str(len(body)))
        request.end_headers()
        if send_body:
            request.wfile.write(body)

    def stop(self) -> None:
        """Stop serving and free the port (the page's next look finds nothing there)."""
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None


__all__ = ["FILES_PATH", "RECONNECT_SCRIPT", "STATUS_PATH", "ViewerPage", "with_reconnect_script"]
