"""Telling a run's observers, and its events: to ``events.jsonl`` and to every observer.

An observer watches and never ends a run: one that raises is said in one line (once per
observer and method, on the ``ppg_core`` logger) and training goes on; the others are still
told (tests/test_trainer.py's failing observer).
"""

from __future__ import annotations

import logging
import queue

from ppg_core.records import EventKind, EventRecord, Observer
from ppg_core.run_files import RunFiles

logger = logging.getLogger("ppg_core.trainer")


class RunEvents:
    """The observers of one run (a list the caller may still add to) and its event log."""

    def __init__(self, observers: list[Observer], files: RunFiles) -> None:
        self.observers = observers
        self.files = files
        self._notes: queue.SimpleQueue[tuple[EventKind, str]] = queue.SimpleQueue()
        self._failed: set[tuple[int, str]] = set()
        """(observer, method) pairs that raised and were said once."""

    def tell(self, method: str, *record: object) -> None:
        """Call ``method`` of every observer."""
        for observer in self.observers:
            try:
                getattr(observer, method)(*record)
            except Exception as error:
                key = (id(observer), method)
                if key not in self._failed:
                    self._failed.add(key)
                    logger.warning(
                        "observer %s failed in %s (%s: %s); training goes on without it there",
                        type(observer).__name__, method, type(error).__name__, error,
                    )  # fmt: skip

    def event(self, event: EventRecord) -> None:
        self.files.append_event(event)
        self.tell("on_event", event)

    def note(self, kind: EventKind, message: str) -> None:
        """An event that happened to a part of the app (a lost live view), from any thread:
        it joins the run's events at the next :meth:`take_notes`."""
        self._notes.put((kind, message))

    def take_notes(self) -> list[tuple[EventKind, str]]:
        notes = []
        while not self._notes.empty():
            notes.append(self._notes.get())
        return notes
