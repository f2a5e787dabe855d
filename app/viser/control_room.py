"""The viser control room: the live plane as a 2D scatter with axes, its counts, and the controls.

rerun is the log and the time machine; this page is where a person acts. It shows the
latest snapshot (at most ``refresh_hz`` times a second, from its own thread: the trainer's
thread only hands records over, and every page update and folder listing happens there), and writes
into the run's :class:`ppg_core.control.Control`: pause, resume, step one policy iteration,
step one epoch, and new bounds, target KL, iteration count and policy learning rate from
the next epoch on. Every change the trainer applies becomes an event in run.rrd. A refused
value shows its reason in the page and changes nothing. All browsers share one state.
"""

from __future__ import annotations

import queue
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from ppg_core.algorithms import PPG_CLIP, algorithm
from ppg_core.control import Control
from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo
from ppg_core.settings import SETTING_RANGES, Settings, SettingsError

from ..plane_geometry import PlaneLines
from .forms import SettingsForm
from .lab import WhatIfLab
from .pages import ViserPage, stop_server
from .plane_plot import add_plane, show_plane
from .robot_scene import RobotScene

DEFAULT_PORT = 8080

__all__ = ["DEFAULT_PORT", "ControlRoom", "record_lines"]


def record_lines(record: IterationRecord, algo: str) -> PlaneLines:
    """The clip lines of a snapshot: its run's rule, under the settings in force then."""
    return PlaneLines.of_settings(algorithm(algo).clip_rule, record.settings)


class ControlRoom(ViserPage, BaseObserver):
    """A viser server bound to loopback (by default) that shows and steers a live run."""

    def __init__(
        self, control: Control, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, refresh_hz: float = 10.0
    ) -> None:
        ViserPage.__init__(self, host, port, "ppg-viz control room")
        self.control = control
        self.refresh_secs = 1.0 / refresh_hz
        self._latest: IterationRecord | None = None
        self._shown_update = -1
        self._lock = threading.Lock()
        self._algo = "ppg"
        self._stop = threading.Event()
        self._work: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        """Page updates handed over by the observer methods, run in order on the refresh thread."""
        self.frames_shown = 0
        self._build()
        self.robot = RobotScene(self.server)
        self._thread = threading.Thread(target=self._refresh_loop, daemon=True, name="control-room")
        self._thread.start()

    # ---- the page --------------------------------------------------------------------------

    def _build(self) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown("## ppg-viz control room\nwaiting for the run to start ...")
        self.status = gui.add_markdown("**status:** starting")
        tabs = gui.add_tab_group()
        self.live_tab = tabs.add_tab("live run")
        self.lab_tab = tabs.add_tab("what-if lab")
        self.lab: WhatIfLab | None = None
        with self.lab_tab:
            self.lab_placeholder = gui.add_markdown("The lab opens when the run has started.")
        with self.live_tab:
            self._build_live(gui)

    def _build_live(self, gui) -> None:
        self.plane = add_plane(
            gui,
            "advantage-policy plane: x = A-hat, y = d = log pi - log pi_old",
            PlaneLines.of_settings(PPG_CLIP, Settings()),
        )
        self.counts = gui.add_markdown("")
        with gui.add_folder("run"):
            self.pause_button = gui.add_button("pause")
            self.resume_button = gui.add_button("resume")
            self.step_iteration_button = gui.add_button("step one policy iteration")
            self.step_epoch_button = gui.add_button("step one epoch")
        with gui.add_folder("settings (apply from the next epoch)"):
            self.form = SettingsForm(gui)
            self.apply_button = gui.add_button("apply")
        self.message = gui.add_markdown("")
        self.events = gui.add_markdown("")
        self._event_lines: list[str] = []
        self.pause_button.on_click(lambda _: self._act(self.control.pause, "paused at the next boundary"))
        self.resume_button.on_click(lambda _: self._act(self.control.resume, "running"))
        self.step_iteration_button.on_click(
            lambda _: self._act(self.control.step_iteration, "stepping one policy iteration")
        )
        self.step_epoch_button.on_click(lambda _: self._act(self.control.step_epoch, "stepping one epoch"))
        self.apply_button.on_click(lambda _: self.apply_settings())

    def _act(self, action, message: str) -> None:
        action()
        self.message.content = f"**ok:** {message}"
        self._show_status()

    def apply_settings(self) -> bool:
        """Parse the inputs and queue them; a bad value is refused with a visible message."""
        try:
            applied = self.form.queue(self.control)
        except SettingsError as error:
            self.message.content = f"**refused, nothing changed:** {error}"
            return False
        values = ", ".join(f"{setting.symbol} {getattr(applied, name)}" for name, setting in SETTING_RANGES.items())
        self.message.content = f"**queued for the next epoch:** {values}"
        return True

    # ---- observer --------------------------------------------------------------------------

    # Each method is called on the trainer's thread and only hands its work to the refresh
    # thread: drawing and listing the run folder never hold up training (the Observer contract).

    def on_run_start(self, info: RunInfo) -> None:
        self._algo = info.algo or info.producer.clip_rule
        self._work.put(lambda: self._show_run(info))

    def _show_run(self, info: RunInfo) -> None:
        self.title.content = f"## {info.title}\nrun folder `{info.run_dir}`"
        self.form.show(info.settings)
        if self.lab is None:
            with self.lab_tab:
                self.lab_placeholder.remove()
                self.lab = WhatIfLab(self.server.gui, Path(info.run_dir))

    def on_iteration(self, record: IterationRecord) -> None:
        with self._lock:
            self._latest = record  # only the newest matters: the page shows at most 10 a second

    def on_epoch(self, record: EpochRecord) -> None:
        self._work.put(lambda: self._show_epoch(record))

    def _show_epoch(self, record: EpochRecord) -> None:
        if self.lab is not None:
            self.lab.refresh()  # a kept epoch may have been written
        returns = f"{record.return_mean:.1f}" if record.episode_returns.size else "-"
        self._add_event(f"epoch {record.epoch}: return {returns}, stop {record.stop_iteration}, kl {record.kl_k1:+.4f}")

    def on_event(self, record: EventRecord) -> None:
        if record.kind in ("control", "early_stop", "nan_guard", "resume", "stopped"):
            line = f"[{record.kind}] epoch {record.epoch}: {record.message}"
            self._work.put(lambda: self._add_event(line))

    def _add_event(self, line: str) -> None:
        self._event_lines = [*self._event_lines[-7:], line]
        self.events.content = "**events**\n\n" + "\n".join(f"- {text}" for text in reversed(self._event_lines))

    def _show_status(self) -> None:
        state = "paused" if self.control.paused else "running"
        record = self._latest
        where = f" at epoch {record.epoch}, iteration {record.iteration}" if record is not None else ""
        self.status.content = f"**status:** {state}{where}"

    def _run_handed_over(self) -> None:
        while True:
            try:
                work = self._work.get_nowait()
            except queue.Empty:
                return
            try:
                work()
            except Exception as error:  # a page update that fails must not end the page's refresh
                print(f"ppg-viz: the control room could not update its page: {error!r}", file=sys.stderr, flush=True)

    def _refresh_loop(self) -> None:
        while True:
            stopping = self._stop.wait(self.refresh_secs)
            self._run_handed_over()  # also on the way out: the last epoch's line is shown
            if stopping:
                return
            with self._lock:
                record = self._latest
            self._show_status()
            if record is None or record.update == self._shown_update:
                continue
            self.show_record(record)

    def show_record(self, record: IterationRecord) -> None:
        """Draw one snapshot: the plane, its counts and its statistics."""
        self._shown_update = record.update
        show_plane(self.plane, record.advantages, record.log_ratio, record_lines(record, self._algo))
        counts, stats = record.stats.counts, record.stats
        upper, lower = counts.clipped(algorithm(self._algo).clip_rule)
        self.counts.content = (
            f"| Q1 | Q2 | Q3 | Q4 | on axis | clipped upper | clipped lower |\n|---|---|---|---|---|---|---|\n"
            f"| {counts.q1} | {counts.q2} | {counts.q3} | {counts.q4} | {counts.axis} | {upper} | {lower} |\n\n"
            f"update {record.update}: L {stats.objective:+.5f} (pos {stats.objective_pos:+.5f}, "
            f"neg {stats.objective_neg:+.5f}), kl k1 {stats.kl_k1:+.5f}, exact {stats.kl_exact:.5f}, "
            f"entropy {stats.entropy:.4f}"
        )
        self.frames_shown += 1

    def show_robot_clip(self, shapes, epoch: int, body_poses, seconds_per_frame: float) -> None:
        """A robot renderer's pose sink: play the clip's body poses in the 3D scene."""
        self.robot.show_clip(shapes, epoch, body_poses, seconds_per_frame)

    def stop_refresh(self) -> None:
        """Stop the live refresh: from then on the page shows only what :meth:`show_record` is given."""
        self._stop.set()
        self._thread.join(timeout=5)

    def stop(self) -> None:
        self.robot.stop()
        self.stop_refresh()
        if self.lab is not None:
            self.lab.close()
        stop_server(self.server)

    def on_run_end(self) -> None:
        self._work.put(self._show_status)
