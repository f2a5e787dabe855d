"""Every exit code a ``ppg-viz`` command ends with, defined once (the README's "When something breaks" says them too)."""

from __future__ import annotations

from typing import Final

EXIT_OK: Final = 0
"""Done: training finished, or a server was stopped with Ctrl-C, SIGTERM or ``--serve-secs``."""
EXIT_FAILED_RUNS: Final = 1
"""``ppg-viz grid``: some runs failed twice (the grid names them; the report leaves them out)."""
EXIT_BAD_INPUT: Final = 2
"""Bad input, said in one line naming the fix; also a training run stopped by a NaN or inf (the
last good checkpoint is kept). Nothing was started or overwritten."""
EXIT_ENV_WORKER_DIED: Final = 3
"""A training run stopped because an env worker process died (its last checkpoint resumes)."""
EXIT_RUN_FOLDER: Final = 4
"""A training run stopped because its folder could not be written (full, read-only); nothing is half-written."""
EXIT_INTERRUPTED: Final = 130
"""Ctrl-C or SIGTERM during training or a grid (128 + SIGINT, as shells report it); finished epochs are kept."""
