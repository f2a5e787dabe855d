"""The allocator tuning: freed tensor blocks are reused without new page faults."""

from __future__ import annotations

import subprocess
import sys

import pytest

# Run in a fresh interpreter: the tuning is for the whole process and cannot be undone.
_PROBE = """
import resource, sys
from ppg_core.allocator import keep_freed_memory
from ppg_core.whatif import load_kept_epoch, rerun_epoch
from app.lessons import DEMO_BATCH_PATH
if sys.argv[1] == "tuned":
    assert keep_freed_memory()
kept = load_kept_epoch(DEMO_BATCH_PATH)
rerun_epoch(kept, target_kl=None, max_iterations=20)  # warm up: the heap grows to its working size
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(4):
    rerun_epoch(kept, target_kl=None, max_iterations=40)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    done = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True, timeout=120)
    return int(done.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_cuts_the_page_faults_of_policy_iterations() -> None:
    tuned, default = _faults("tuned"), _faults("default")
    # Seen here for four 40-iteration re-runs: 11 to 775 tuned against 5 100 to 21 500 with
    # glibc's defaults (the policy pass allocates less than autograd did, so the defaults
    # fault less than the 13 000 to 48 000 of three 20-iteration re-runs they used to).
    assert tuned * 4 < default, f"{tuned} page faults tuned against {default} with glibc's defaults"
