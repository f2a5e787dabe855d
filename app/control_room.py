"""The viser control room: the live plane as a 2D scatter with axes, its counts, and the controls.

rerun is the log and the time machine; this page is where a person acts. It shows the
latest snapshot (at most ``refresh_hz`` times a second, from its own thread), and writes
into the run's :class:`ppg_core.control.Control`: pause, resume, step one policy iteration,
step one epoch, and new bounds, target KL, iteration count and policy learning rate from
the next epoch on. Every change the trainer applies becomes an event in run.rrd. A refused
value shows its reason in the page and changes nothing. All browsers share one state.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading

import numpy as np
import viser
import viser.uplot as uplot

from app.palette import CLASS_COLOURS, CLIP_LINE
from app.viewer import next_free_port
from ppg_core.control import Control, ControlError
from ppg_core.objectives import PointClass, classify_points, clip_rule_of, clip_thresholds
from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo

DEFAULT_PORT = 8080


def css(rgba: tuple[int, int, int, int]) -> str:
    red, green, blue, alpha = rgba
    return f"rgba({red}, {green}, {blue}, {alpha / 255:.2f})"


def plane_series(
    record: IterationRecord, algo: str, max_points: int = 4000
) -> tuple[tuple[np.ndarray, ...], list[int]]:
    """uPlot data for one snapshot: sorted x, one y column per class (NaN elsewhere), then
    the two clip lines. Returns ``(data, class ids in column order)``."""
    advantages, log_ratio = record.advantages, record.log_ratio
    if advantages.shape[0] > max_points:
        chosen = np.linspace(0, advantages.shape[0] - 1, max_points).round().astype(np.int64)
        advantages, log_ratio = advantages[chosen], log_ratio[chosen]
    order = np.argsort(advantages, kind="stable")  # uPlot wants x ascending
    x, y = advantages[order].astype(np.float64), log_ratio[order].astype(np.float64)
    settings = record.settings
    upper, lower = clip_thresholds(
        clip_rule_of(algo), upper=settings.upper, lower=settings.lower, clip_ratio=settings.clip_ratio
    )  # type: ignore[arg-type]
    classes = classify_points(x.astype(np.float32), y.astype(np.float32), upper_line=upper, lower_line=lower)
    class_ids = list(PointClass.NAMES)
    columns = [np.where(classes == class_id, y, np.nan) for class_id in class_ids]
    upper_line = np.where(x >= 0, upper if math.isfinite(upper) else np.nan, np.nan)
    lower_line = np.where(x < 0, lower if math.isfinite(lower) else np.nan, np.nan)
    return (x, *columns, upper_line, lower_line), class_ids


class ControlRoom(BaseObserver):
    """A viser server bound to loopback (by default) that shows and steers a live run."""

    def __init__(
        self, control: Control, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, refresh_hz: float = 10.0
    ) -> None:
        self.control = control
        self.host = host
        self.port = next_free_port(host, port)
        self.refresh_secs = 1.0 / refresh_hz
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; ours prints the URL
            self.server = viser.ViserServer(host=host, port=self.port, label="ppg-viz control room", verbose=False)
        self._latest: IterationRecord | None = None
        self._shown_update = -1
        self._lock = threading.Lock()
        self._algo = "ppg"
        self._stop = threading.Event()
        self.frames_shown = 0
        self._build()
        self._thread = threading.Thread(target=self._refresh_loop, daemon=True, name="control-room")
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://{'127.0.0.1' if self.host in ('0.0.0.0', 'localhost') else self.host}:{self.port}/"

    # ---- the page --------------------------------------------------------------------------

    def _build(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_logo=False)
        self.title = gui.add_markdown("## ppg-viz control room\nwaiting for the run to start ...")
        self.status = gui.add_markdown("**status:** starting")
        series = [uplot.Series(label="A-hat")]
        for class_id, name in PointClass.NAMES.items():
            colour = css(CLASS_COLOURS[class_id])
            series.append(
                uplot.Series(
                    label=name,
                    stroke=colour,
                    width=0,
                    points=uplot.Series_Points(show=True, size=3, space=0, fill=colour, stroke=colour),
                )
            )
        for name in ("u_b", "l_b"):
            series.append(
                uplot.Series(label=name, stroke=css(CLIP_LINE), width=2, points=uplot.Series_Points(show=False))
            )
        empty = tuple(np.zeros(1) for _ in series)
        self.plane = gui.add_uplot(
            empty,
            tuple(series),
            title="advantage-policy plane: x = A-hat, y = d = log pi - log pi_old",
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=False, range=(-0.4, 0.4))},
            axes=(uplot.Axis(label="A-hat"), uplot.Axis(label="d")),
            aspect=1.3,
        )
        self.counts = gui.add_markdown("")
        with gui.add_folder("run"):
            self.pause_button = gui.add_button("pause")
            self.resume_button = gui.add_button("resume")
            self.step_iteration_button = gui.add_button("step one policy iteration")
            self.step_epoch_button = gui.add_button("step one epoch")
        with gui.add_folder("settings (apply from the next epoch)"):
            self.upper_input = gui.add_text("u_b (PPG upper bound, > 0)", "0.2")
            self.lower_input = gui.add_text("l_b (PPG lower bound, < 0)", "-0.2")
            self.clip_ratio_input = gui.add_text("eps (PPO clip ratio, in (0, 1))", "0.2")
            self.target_kl_input = gui.add_text("target KL (> 0, or none)", "0.015")
            self.iterations_input = gui.add_text("max policy iterations (>= 1)", "80")
            self.pi_lr_input = gui.add_text("policy learning rate (in (0, 1])", "0.0003")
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
        fields = {
            "upper": self.upper_input.value,
            "lower": self.lower_input.value,
            "clip_ratio": self.clip_ratio_input.value,
            "pi_lr": self.pi_lr_input.value,
        }
        try:
            values: dict[str, float | int | None] = {}
            for name, text in fields.items():
                values[name] = parse_number(text, name)
            target = self.target_kl_input.value.strip().lower()
            values["target_kl"] = None if target in ("none", "off", "") else parse_number(target, "target KL")
            iterations = parse_number(self.iterations_input.value, "max iterations")
            if iterations != int(iterations):
                raise ControlError(f"max iterations must be a whole number, got {self.iterations_input.value!r}")
            values["max_iterations"] = int(iterations)
            applied = self.control.update(**values)  # type: ignore[arg-type]
        except ControlError as error:
            self.message.content = f"**refused, nothing changed:** {error}"
            return False
        self.message.content = (
            f"**queued for the next epoch:** u_b {applied.upper}, l_b {applied.lower}, eps {applied.clip_ratio}, "
            f"target KL {applied.target_kl}, iterations {applied.max_iterations}, pi lr {applied.pi_lr}"
        )
        return True

    # ---- observer --------------------------------------------------------------------------

    def on_run_start(self, info: RunInfo) -> None:
        self._algo = info.algo
        self.title.content = f"## {info.algo} on {info.env_id}\nrun folder `{info.run_dir}`"
        settings = info.settings
        self.upper_input.value, self.lower_input.value = str(settings.upper), str(settings.lower)
        self.clip_ratio_input.value, self.pi_lr_input.value = str(settings.clip_ratio), str(settings.pi_lr)
        self.target_kl_input.value = "none" if settings.target_kl is None else str(settings.target_kl)
        self.iterations_input.value = str(settings.max_iterations)

    def on_iteration(self, record: IterationRecord) -> None:
        with self._lock:
            self._latest = record  # only the newest matters: the page shows at most 10 a second

    def on_epoch(self, record: EpochRecord) -> None:
        returns = f"{record.return_mean:.1f}" if record.episode_returns.size else "-"
        self._add_event(f"epoch {record.epoch}: return {returns}, stop {record.stop_iteration}, kl {record.kl_k1:+.4f}")

    def on_event(self, record: EventRecord) -> None:
        if record.kind in ("control", "early_stop", "nan_guard", "resume", "stopped"):
            self._add_event(f"[{record.kind}] epoch {record.epoch}: {record.message}")

    def _add_event(self, line: str) -> None:
        self._event_lines = [*self._event_lines[-7:], line]
        self.events.content = "**events**\n\n" + "\n".join(f"- {text}" for text in reversed(self._event_lines))

    def _show_status(self) -> None:
        state = "paused" if self.control.paused else "running"
        record = self._latest
        where = f" at epoch {record.epoch}, iteration {record.iteration}" if record is not None else ""
        self.status.content = f"**status:** {state}{where}"

    def _refresh_loop(self) -> None:
        while not self._stop.wait(self.refresh_secs):
            with self._lock:
                record = self._latest
            self._show_status()
            if record is None or record.update == self._shown_update:
                continue
            self._shown_update = record.update
            data, _ = plane_series(record, self._algo)
            self.plane.data = data
            limit = max(0.25, float(np.nanmax(np.abs(record.log_ratio))) * 1.1 if record.log_ratio.size else 0.25)
            self.plane.scales = {
                "x": uplot.Scale(time=False, auto=True),
                "y": uplot.Scale(auto=False, range=(-limit, limit)),
            }
            counts, stats = record.stats.counts, record.stats
            upper, lower = counts.clipped(clip_rule_of(self._algo))  # type: ignore[arg-type]
            self.counts.content = (
                f"| Q1 | Q2 | Q3 | Q4 | on axis | clipped upper | clipped lower |\n|---|---|---|---|---|---|---|\n"
                f"| {counts.q1} | {counts.q2} | {counts.q3} | {counts.q4} | {counts.axis} | {upper} | {lower} |\n\n"
                f"L {stats.objective:+.5f} (pos {stats.objective_pos:+.5f}, neg {stats.objective_neg:+.5f}), "
                f"kl k1 {stats.kl_k1:+.5f}, exact {stats.kl_exact:.5f}, entropy {stats.entropy:.4f}"
            )
            self.frames_shown += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    def on_run_end(self) -> None:
        self._show_status()


def parse_number(text: str, name: str) -> float:
    """A finite number from a text field, or a :class:`ControlError` naming the field."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ControlError(f"{name}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ControlError(f"{name}: {text!r} is not a finite number")
    return value
