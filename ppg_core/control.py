"""Steering a run from another thread: pause, resume, step, and new settings.

Control goes one way: the app writes here; the trainer reads only at its boundaries
(between policy iterations, and between epochs) and records every change it applies.
New settings take effect from the next epoch on, never mid-epoch, so that every epoch is
one coherent application of Algorithm 1.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Literal

from ppg_core.settings import SETTING_RANGES, Settings, SettingsError

Boundary = Literal["iteration", "epoch"]


class Control:
    """Thread-safe switches a person flips while the trainer runs.

    - :meth:`pause` stops the trainer at its next boundary (between policy iterations, or
      before the next roll-out); :meth:`resume` lets it go on.
    - :meth:`step_iteration`, while paused, moves one snapshot on: one policy step and the
      snapshot after it (or, before an epoch, the roll-out and its snapshot 0), then pauses.
    - :meth:`step_epoch`, while paused, runs to the end of the current epoch, or a whole
      epoch when paused before one, then pauses.
    - :meth:`update` queues new settings; the trainer applies them before the next epoch.
    - :meth:`stop` ends the run cleanly at the next boundary (the last epoch is kept).
    """

    def __init__(self, *, paused: bool = False) -> None:
        self._condition = threading.Condition()
        self._paused = paused
        self._stop = False
        self._grant: Boundary | None = None
        self._epoch_passes = 0
        self._waiting_at: Boundary | None = None
        self._pending: dict[str, float | int | None] = {}
        """The :class:`Settings` fields a queued update changes (the others stay as they are)."""
        self._current: Settings | None = None

    # ---- the app's side ------------------------------------------------------------------

    def pause(self) -> None:
        with self._condition:
            self._paused = True
            self._grant = None

    def resume(self) -> None:
        with self._condition:
            self._paused = False
            self._grant = None
            self._condition.notify_all()

    def step_iteration(self) -> None:
        """While paused, move on by one snapshot, then pause again."""
        with self._condition:
            self._paused = True
            self._grant = "iteration"
            self._condition.notify_all()

    def step_epoch(self) -> None:
        """While paused, run to the next epoch boundary."""
        with self._condition:
            self._paused = True
            self._grant = "epoch"
            # Waiting before a roll-out: run that whole epoch. Mid-epoch: run to its end.
            self._epoch_passes = 1 if self._waiting_at == "epoch" else 0
            self._condition.notify_all()

    def stop(self) -> None:
        with self._condition:
            self._stop = True
            self._condition.notify_all()

    def update(self, **changes: float | int | None) -> Settings:
        """Queue new settings for the next epoch, by :class:`Settings` field name; returns what will apply.

        A setting not named keeps its value; ``target_kl=None`` means never stop early.

        Raises:
            SettingsError: a name that is no steerable setting, a value out of range
                (:meth:`Settings.validate`), or the run has not started; nothing is queued then.
        """
        unknown = sorted(set(changes) - set(SETTING_RANGES))
        if unknown:
            raise SettingsError(f"{', '.join(unknown)}: not a steerable setting; one of {', '.join(SETTING_RANGES)}")
        with self._condition:
            if self._current is None:
                raise SettingsError("the run has not started yet: try again once it has")
            merged = {**self._pending, **changes}
            candidate = dataclasses.replace(self._current, **merged).validate()  # type: ignore[arg-type]
            self._pending = merged
            return candidate

    @property
    def paused(self) -> bool:
        with self._condition:
            return self._paused

    @property
    def stop_requested(self) -> bool:
        with self._condition:
            return self._stop

    @property
    def settings(self) -> Settings | None:
        """The settings in force (None before the run starts)."""
        with self._condition:
            return self._current

    # ---- the trainer's side --------------------------------------------------------------

    def attach(self, settings: Settings) -> None:
        with self._condition:
            self._current = settings

    def take_settings(self, current: Settings) -> Settings | None:
        """The new settings to apply at this epoch boundary, or None if nothing changed."""
        with self._condition:
            if not self._pending:
                return None
            # The names and values were checked by update(), field by field.
            candidate = dataclasses.replace(current, **self._pending)  # type: ignore[arg-type]
            self._pending = {}
            if candidate == current:
                return None
            self._current = candidate
            return candidate

    def wait_at(self, boundary: Boundary) -> bool:
        """Block while paused at this boundary. Returns True if the trainer waited.

        ``"epoch"`` is the boundary before an epoch's roll-out; ``"iteration"`` the one
        between two policy iterations.
        """
        with self._condition:
            waited = False
            self._waiting_at = boundary
            try:
                while self._paused and not self._stop:
                    if self._grant == "iteration":
                        self._grant = None  # one boundary granted, then pause again
                        return waited
                    if self._grant == "epoch":
                        if boundary == "iteration":
                            return waited
                        if self._epoch_passes > 0:
                            self._epoch_passes -= 1
                            return waited
                        self._grant = None  # reached the next epoch boundary: pause here
                    waited = True
                    self._condition.wait(timeout=0.5)
                return waited
            finally:
                self._waiting_at = None
