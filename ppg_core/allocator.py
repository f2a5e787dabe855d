"""Keep freed tensor memory in the process instead of handing it back to the kernel.

Every policy iteration allocates and frees the same few megabytes of activations and
gradients (``[N, hidden]`` float32 tensors of about 1 MB for a 4000-sample batch). With
glibc's default settings those blocks are mapped and unmapped, or trimmed off the heap's
top, again and again, and every reuse first-touches fresh pages: thousands of page faults
per re-run of an epoch, which cost more and vary more inside a virtual machine. Raising
the mmap and trim thresholds keeps the blocks on the heap for the next iteration. This is
what PyTorch's CPU performance guide gets by preloading a caching allocator (jemalloc,
TCMalloc); here it is two ``mallopt`` calls, made once by the command-line entry points.

``python bench/whatif.py`` prints the effect side by side; see the README for figures.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
"""Blocks below this come from the heap, not from their own mapping (glibc's maximum)."""
TRIM_THRESHOLD_BYTES = 256 << 20
"""Free memory at the heap's top is handed back only beyond this."""


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; False where there is no glibc.

    Both must be set: fixing one turns off glibc's dynamic adjustment of the other, and
    fixing the trim threshold alone makes every 1 MB tensor a fresh mapping.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
