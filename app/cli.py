"""The ``ppg-viz`` command line's entry point (``ppg-viz ...`` and ``python -m ppg_viz.cli ...``).

Kept light on purpose: a process that multiprocessing spawns (an env worker, the robot
renderer) imports the main module before it runs, and an env worker needs neither torch nor
tyro, so the commands (:mod:`ppg_viz.commands`) load only when ``main`` runs.
"""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from .commands import main as run_command

    return run_command(argv)


if __name__ == "__main__":
    raise SystemExit(main())
