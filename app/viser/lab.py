"""The what-if lab: re-run a kept epoch's policy iterations under another rule, side by side with the record.

A kept epoch (``batches/epoch_XXXXX.pt``) holds the roll-out batch and theta_old, so its
policy iterations can be re-run from the same start under another algorithm, other bounds,
another target KL or none (:mod:`ppg_core.whatif`). The "recorded" side is the re-run with
the run's own settings, which reproduces the recorded snapshots exactly (tests/test_whatif.py);
the "what-if" side is the learner's. Both clouds, their objective, KL and clip-count curves,
iteration by iteration.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppg_core.algorithms import NAMES, PPG_CLIP, AlgorithmName, algorithm
from ppg_core.config import ConfigError
from ppg_core.policy_update import Snapshot
from ppg_core.records import Settings
from ppg_core.settings import SettingsError
from ppg_core.whatif import KeptEpoch, load_kept_epoch, rerun_epoch

from ..palette import KL_COLOURS, OBJECTIVE_COLOURS
from ..plane_geometry import PlaneLines
from .forms import SettingsForm
from .plane_plot import add_curves, add_plane, css, curve_columns, show_plane

NO_EPOCH = "(no kept epoch yet)"


@dataclass(frozen=True)
class LabRun:
    """One side of the comparison: the rule it ran under and every snapshot."""

    algo: AlgorithmName
    settings: Settings
    snapshots: list[Snapshot]

    def at(self, iteration: int) -> Snapshot:
        """The snapshot at ``iteration``, or the last one if the run stopped before it."""
        return self.snapshots[min(iteration, len(self.snapshots) - 1)]

    def lines(self) -> PlaneLines:
        return PlaneLines.of_settings(algorithm(self.algo).clip_rule, self.settings)

    def curve(self, name: str) -> np.ndarray:
        if name == "clipped":
            rule = algorithm(self.algo).clip_rule
            return np.array([sum(snapshot.stats.counts.clipped(rule)) for snapshot in self.snapshots], dtype=float)
        return np.array([getattr(snapshot.stats, name) for snapshot in self.snapshots], dtype=float)

    def summary(self) -> str:
        last = self.snapshots[-1]
        stop = f"early stop at {last.iteration}" if last.early_stop else f"all {last.iteration} steps"
        clipped = sum(last.stats.counts.clipped(algorithm(self.algo).clip_rule))
        return f"{self.algo}: {stop}, k1 {last.stats.kl_k1:+.4f}, L {last.stats.objective:+.4f}, clipped {clipped}"


def kept_epochs(run_dir: Path) -> list[int]:
    """The epochs a run folder keeps a batch of, in order."""
    folder = run_dir / "batches"
    if not folder.is_dir():
        return []
    return sorted(int(path.stem.split("_")[1]) for path in folder.glob("epoch_*.pt"))


class WhatIfLab:
    """The lab's panel inside a viser GUI container (a tab of the control room or of ``ppg-viz open``)."""

    def __init__(self, gui, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.kept: KeptEpoch | None = None
        self.recorded: LabRun | None = None
        self.whatif: LabRun | None = None
        self._work_lock = threading.Lock()
        self._show_last = False
        self._worker: threading.Thread | None = None
        gui.add_markdown(
            "Pick a kept epoch and re-run its policy iterations from theta_old under another rule. "
            "Left: the record (the run's own settings, reproduced exactly). Right: the what-if."
        )
        self.epoch_input = gui.add_dropdown("kept epoch", (NO_EPOCH,))
        self.refresh_button = gui.add_button("refresh the list")
        self.algo_input = gui.add_dropdown("algorithm", NAMES, initial_value="ppg")
        self.form = SettingsForm(gui)
        self.run_button = gui.add_button("re-run the epoch")
        self.message = gui.add_markdown("")
        self.iteration_input = gui.add_slider("iteration", min=0, max=1, step=1, initial_value=0)
        blank = PlaneLines.of_settings(PPG_CLIP, Settings())
        self.recorded_plane = add_plane(gui, "recorded", blank, aspect=1.2)
        self.whatif_plane = add_plane(gui, "what-if", blank, aspect=1.2)
        self.objective_plot = add_curves(gui, "objective L", ("recorded", "what-if"),
                                         (css(OBJECTIVE_COLOURS["all"]), css(OBJECTIVE_COLOURS["pos"])))  # fmt: skip
        self.kl_plot = add_curves(gui, "k1 = mean(-d) (the early-stop quantity)", ("recorded", "what-if", "target"),
                                  (css(KL_COLOURS["k1"]), css(KL_COLOURS["exact"]), css(KL_COLOURS["target"])))  # fmt: skip
        self.clipped_plot = add_curves(gui, "clipped samples", ("recorded", "what-if"),
                                       (css(OBJECTIVE_COLOURS["neg"]), css(KL_COLOURS["k3"])))  # fmt: skip
        self.summary = gui.add_markdown("")
        self.refresh_button.on_click(lambda _: self.refresh())
        self.epoch_input.on_update(lambda _: self._start(self._load_selected))
        self.run_button.on_click(lambda _: self._start(self.run_whatif))
        self.iteration_input.on_update(lambda _: self.show())
        self.refresh()

    # ---- actions -----------------------------------------------------------------------------

    def refresh(self) -> list[int]:
        """Re-list the kept epochs (a live run keeps more as it goes)."""
        epochs = kept_epochs(self.run_dir)
        options = tuple(f"epoch {epoch}" for epoch in epochs) or (NO_EPOCH,)
        current = self.epoch_input.value
        self.epoch_input.options = options
        if current in options:
            self.epoch_input.value = current
        if epochs and self.kept is None and not self._work_lock.locked():
            self._start(lambda: self.load(epochs[0]))  # show something at once: the first kept epoch
        return epochs

    def _start(self, work) -> None:
        """Run ``work`` off the page's thread; a click while a re-run is in progress is refused, not queued."""
        if self._work_lock.locked():
            self.message.content = "**busy:** a re-run is in progress"
            return
        # Not a daemon: a re-run is torch work, which must end before the interpreter does (close()).
        self._worker = threading.Thread(target=work, name="what-if")
        self._worker.start()

    def close(self) -> None:
        """Wait for a re-run in progress (torch must not be mid-call when the interpreter exits)."""
        if self._worker is not None:
            self._worker.join()

    def _load_selected(self) -> None:
        value = self.epoch_input.value
        if value == NO_EPOCH:
            return
        self.load(int(value.split()[1]))

    def load(self, epoch: int) -> bool:
        """Load a kept epoch, re-run it with its own settings (the record) and show it."""
        with self._work_lock:
            return self._load(epoch)

    def _load(self, epoch: int) -> bool:
        try:
            kept = load_kept_epoch(self.run_dir / "batches" / f"epoch_{epoch:05d}.pt")
        except ConfigError as error:
            self.message.content = f"**refused:** {error}"
            return False
        started = time.perf_counter()
        self.kept = kept
        self.recorded = LabRun(kept.algo, kept.settings, rerun_epoch(kept))
        self.whatif = None
        self.form.show(kept.settings)
        self.algo_input.value = kept.algo
        self._show_last = True
        self.message.content = (
            f"**epoch {epoch}** of {kept.env}: {kept.samples} samples, {kept.algo}; "
            f"record reproduced in {time.perf_counter() - started:.2f} s. Change the rule and re-run."
        )
        self.show()
        return True

    def run_whatif(self) -> bool:
        """Re-run the loaded epoch under the form's algorithm and settings; a bad value is refused."""
        with self._work_lock:
            return self._run_whatif()

    def _run_whatif(self) -> bool:
        if self.kept is None:
            self.message.content = "**refused:** pick a kept epoch first"
            return False
        try:
            settings = self.form.settings()
        except SettingsError as error:
            self.message.content = f"**refused, nothing re-run:** {error}"
            return False
        algo = algorithm(self.algo_input.value).name
        started = time.perf_counter()
        snapshots = rerun_epoch(self.kept, algo=algo, **dataclasses.asdict(settings))
        self.whatif = LabRun(algo, settings, snapshots)
        self._show_last = True
        self.message.content = f"**re-ran** {len(snapshots) - 1} iterations in {time.perf_counter() - started:.2f} s"
        self.show()
        return True

    # ---- drawing -----------------------------------------------------------------------------

    def show(self) -> None:
        if self.kept is None or self.recorded is None:
            return
        runs = [run for run in (self.recorded, self.whatif) if run is not None]
        longest = max(len(run.snapshots) for run in runs) - 1
        if self.iteration_input.max != max(longest, 1):
            self.iteration_input.max = max(longest, 1)
        if self._show_last:  # a new run: show where it ended, the slider goes back from there
            self._show_last = False
            self.iteration_input.value = longest
        iteration = min(int(self.iteration_input.value), longest)
        advantages = self.kept.state["advantages"].numpy()
        for run, plane in ((self.recorded, self.recorded_plane), (self.whatif, self.whatif_plane)):
            if run is not None:
                show_plane(plane, advantages, run.at(iteration).log_ratio.numpy(), run.lines())
        whatif = self.whatif
        empty = np.zeros(0)

        def other(name: str) -> np.ndarray:
            return whatif.curve(name) if whatif is not None else empty

        self.objective_plot.data = curve_columns(self.recorded.curve("objective"), other("objective"))
        targets = [run.settings.target_kl for run in runs if run.settings.target_kl is not None]
        target = np.full(longest + 1, targets[0] if targets else np.nan)
        self.kl_plot.data = curve_columns(self.recorded.curve("kl_k1"), other("kl_k1"), target)
        self.clipped_plot.data = curve_columns(self.recorded.curve("clipped"), other("clipped"))
        lines = [f"- recorded: {self.recorded.summary()}"]
        if whatif is not None:
            lines.append(f"- what-if: {whatif.summary()}")
        self.summary.content = f"**iteration {iteration}**\n\n" + "\n".join(lines)
