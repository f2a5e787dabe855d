"""Closing a recording that its script never closed: at interpreter exit, before rerun's own
exit handler ends every stream (the script's end, an exception, Ctrl-C all run it)."""

from __future__ import annotations

import atexit
import contextlib
from typing import Protocol


class Closes(Protocol):
    def close(self) -> None: ...


_OPEN: dict[int, Closes] = {}
"""Recordings not closed yet, held until they are: one a loop drops without ``close()`` (a local
of a function that returned) is still closed at exit, its last roll-out kept."""


def _close_open() -> None:
    for recording in list(_OPEN.values()):
        with contextlib.suppress(Exception):
            recording.close()


def close_at_exit(recording: Closes) -> None:
    """Close ``recording`` at interpreter exit if nobody did. atexit runs its handlers
    last-registered first, and rerun registers its own shutdown (which ends every stream) when
    it is first imported: registered again here, once rerun is loaded, this handler runs before
    rerun's, so the last roll-out reaches the file (tests/test_cleanrl.py's script without close())."""
    _OPEN[id(recording)] = recording
    atexit.unregister(_close_open)
    atexit.register(_close_open)


def closed(recording: Closes) -> None:
    """``recording`` was closed: nothing to do for it at exit."""
    _OPEN.pop(id(recording), None)
