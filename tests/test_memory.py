"""The trainer hands the C heap's free pages back after every epoch (ppg_viz.memory)."""

from __future__ import annotations

import numpy as np
import pytest


def resident_megabytes() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_malloc_trim_gives_freed_heap_pages_back() -> None:
    from ppg_viz.memory import malloc_trim

    trim = malloc_trim()
    if trim is None:
        pytest.skip("this C library has no malloc_trim (not glibc): ReturnFreedMemory does nothing here")
    # 100 kB blocks: under glibc's mmap threshold, so they live in the heap. The last one stays,
    # so the heap's top cannot simply shrink when the others are freed: their pages stay resident.
    blocks = [np.ones(100_000 // 8) for _ in range(1500)]
    del blocks[:-1]
    before = resident_megabytes()
    trim()
    after = resident_megabytes()
    assert before - after > 100, f"malloc_trim gave back {before - after:.0f} MB of about 150 MB freed"
    assert float(blocks[0].sum()) == 100_000 // 8  # what is in use is untouched
