"""What every viser page of ppg-viz shares: a server on a free port, quiet, its theme and its URL."""

from __future__ import annotations

import contextlib
import io

import viser

from ..serving import next_free_port, url_host_of


def start_server(host: str, port: int, label: str) -> tuple[viser.ViserServer, int]:
    """A viser server on ``port`` or the next free one above it; returns it and its port.

    viser prints a banner on start and a line on stop; ppg-viz prints the URL itself.
    """
    port = next_free_port(host, port)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    # viser binds the next port itself when this one was taken since it was found free (two
    # ppg-viz started at once): the port is the one it bound.
    return server, server.get_port()


def stop_server(server: viser.ViserServer) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def page_url(host: str, port: int) -> str:
    """The address to open: a wildcard bind is reached on loopback."""
    return f"http://{url_host_of(host)}:{port}/"


class ViserPage:
    """A ppg-viz page: a viser server on ``port`` or the next free one, in the shared theme, and its URL."""

    def __init__(self, host: str, port: int, label: str) -> None:
        self.host = host
        self.server, self.port = start_server(host, port, label)
        self.server.gui.configure_theme(control_width="large", show_logo=False)

    @property
    def url(self) -> str:
        return page_url(self.host, self.port)
