"""Give the C heap's free pages back to the system once an epoch, so a long run's memory stays flat.

Over a 1M-step run the trainer's resident memory grew by a tenth (``bench/soak.py``) while
Python's objects and the bytes glibc's malloc had handed out stayed flat: the growth was
free memory that malloc keeps, in the main heap and in the arenas of the threads that
allocate beside the trainer (the value fit, rerun's and torch's). ``malloc_trim(0)`` returns
every whole free page of every arena; it frees nothing in use, so no result can change.

Only glibc has it; elsewhere (musl, macOS) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

from ppg_core.records import BaseObserver, EpochRecord


def malloc_trim() -> Callable[[], None] | None:
    """glibc's ``malloc_trim(0)`` as a call, or None where the C library has none."""
    name = ctypes.util.find_library("c")
    try:
        function = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None
    if function is None:
        return None
    function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: function(0)


class ReturnFreedMemory(BaseObserver):
    """After every epoch, :func:`malloc_trim` (a few milliseconds against an epoch of seconds)."""

    def __init__(self) -> None:
        self._trim = malloc_trim()

    def on_epoch(self, record: EpochRecord) -> None:
        if self._trim is not None:
            self._trim()
