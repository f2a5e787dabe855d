"""The ``ppg-viz`` command line's entry point (``ppg-viz ...`` and ``python -m ppg_viz.cli ...``).

Kept light on purpose: a process that multiprocessing spawns (an env worker, the robot
renderer) imports the main module before it runs, and an env worker needs neither torch nor
tyro, so the commands (:mod:`ppg_viz.commands`) load only when ``main`` runs.
"""

from __future__ import annotations

import gc
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from .commands import main as run_command

    code = run_command(argv)
    if argv is None:  # the program itself, which exits now
        # The interpreter's collections at exit traverse every object torch and its compiler
        # stack made: 1.2-1.4 s here, after the run is saved and its servers stopped. Frozen,
        # they are skipped (0.2 s); the command has closed its files, and atexit still runs.
        gc.freeze()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
