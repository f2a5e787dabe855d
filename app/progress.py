"""The terminal progress line: one line per epoch (log-file friendly), plus a live line on a TTY."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


class TerminalProgress(BaseObserver):
    """Prints ``epoch  steps  ETA  return  KL  stop iteration  steps/s`` after every epoch.

    On a terminal it also keeps a live line during the policy iterations, rewritten in place
    at most ten times a second and erased before the epoch's line, so a log file only ever
    receives whole lines.
    """

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.live = self.stream.isatty()
        self._total_epochs = 0
        self._start_epoch = 0
        self._started = time.perf_counter()
        self._last_live = 0.0
        self._max_iterations = 0

    def _write(self, text: str) -> None:
        if self.live:
            self.stream.write("\r\033[K")
        self.stream.write(text + "\n")
        self.stream.flush()

    def on_run_start(self, info: RunInfo) -> None:
        self._total_epochs = info.total_epochs or 0  # the trainer always knows it
        self._start_epoch = info.start_epoch
        self._started = time.perf_counter()
        self._max_iterations = info.settings.max_iterations
        verb = "resuming" if info.start_epoch else "training"
        self._write(
            f"{verb} {info.title} (obs {info.obs_dim}, act {info.act_dim}), "
            f"epochs {info.start_epoch}..{self._total_epochs - 1}, run folder {info.run_dir}"
        )

    def on_iteration(self, record: IterationRecord) -> None:
        self._max_iterations = record.settings.max_iterations
        now = time.perf_counter()
        if not self.live or now - self._last_live < 0.1:
            return
        self._last_live = now
        stats = record.stats
        self.stream.write(
            f"\r\033[Kepoch {record.epoch}: iteration {record.iteration}/{record.settings.max_iterations}"
            f"  kl {stats.kl_k1:+.4f}  objective {stats.objective:+.4f}  "
            f"clipped {stats.counts.ppg_clip_upper + stats.counts.ppg_clip_lower}"
        )
        self.stream.flush()

    def on_epoch(self, record: EpochRecord) -> None:
        done = record.epoch + 1 - self._start_epoch
        elapsed = time.perf_counter() - self._started
        remaining = (self._total_epochs - record.epoch - 1) * elapsed / max(done, 1)
        width = len(str(self._total_epochs))
        ret = f"{record.return_mean:9.1f}" if record.episode_returns.size else "        -"
        self._write(
            f"epoch {record.epoch + 1:>{width}}/{self._total_epochs}  steps {record.env_steps:>10,}  "
            f"eta {format_duration(remaining):>6}  return {ret}  kl {record.kl_k1:+.4f}  "
            f"stop {record.stop_iteration:>2}/{self._max_iterations}{'*' if record.early_stopped else ' '}  "
            f"{record.steps_per_second:6.0f} steps/s"
        )

    def on_event(self, record: EventRecord) -> None:
        if record.kind in ("control", "nan_guard", "resume", "resume_inexact", "dropped_frames"):
            self._write(f"[{record.kind}] {record.message}")
