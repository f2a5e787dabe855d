"""``ppg-viz demo``: the guided lessons of the clipping quadrants, on a real Ant batch, in viser.

No training: the page loads the bundled kept epoch (:func:`ppg_viz.lessons.engine.load_demo_batch`),
and each lesson is a short text beside the live plane, with previous and next. The learner
drags u_b and l_b (and, where a lesson iterates, the iteration) and the plane, its counts
and curves follow. A drag starts a re-run of 80 policy iterations (about half a second);
one drawing thread always draws the newest request, so a fast drag never queues re-runs.
"""

from __future__ import annotations

import threading

import numpy as np
import viser.uplot as uplot

from ppg_core.algorithms import PPG_CLIP
from ppg_core.settings import SettingsError

from ..palette import KL_COLOURS, OBJECTIVE_COLOURS
from ..plane_geometry import PlaneLines
from ..viser.pages import ViserPage, stop_server
from ..viser.plane_plot import add_plane, css, curve_columns, show_plane
from ..viser.plane_scene import PlaneScene
from .builders import LESSONS, lesson_by_key
from .engine import DemoBatch
from .views import Lesson, PlaneView

DEFAULT_PORT = 8090

_CURVE_COLOURS = (
    css(OBJECTIVE_COLOURS["pos"]),
    css(OBJECTIVE_COLOURS["neg"]),
    css(KL_COLOURS["k3"]),
    css(KL_COLOURS["exact"]),
    css(KL_COLOURS["exact_reverse"]),
)
_CURVE_LABELS = {
    "q1": "Q1",
    "q2": "Q2",
    "q3": "Q3",
    "q4": "Q4",
    "mean_d_positive": "mean d, A >= 0",
    "mean_d_negative": "mean d, A < 0",
    "clipped": "clipped",
    "clipped_upper": "clipped above u_b",
    "clipped_lower": "clipped below l_b",
    "kl_k1": "k1 = mean(-d)",
    "objective": "objective L",
    "ppg_clipped": "PPG clips",
    "ppo_clipped": "PPO would clip",
    "disagree": "they disagree",
    "kl_k1_no_target": "k1, no target",
    "kl_k1_with_target": "k1, target 0.015",
}
# Curves whose scale is a KL or an objective: drawn on their own plot, apart from the counts.
_SMALL_CURVES = ("kl_k1", "objective", "mean_d_positive", "mean_d_negative", "kl_k1_no_target", "kl_k1_with_target")


def view_lines(view: PlaneView) -> PlaneLines:
    return PlaneLines(view.rule, view.upper, view.lower, view.clip_ratio, faint_rule=view.faint_rule)


class DemoRoom(ViserPage):
    """A viser server with the lessons; every browser sees the same lesson and bounds."""

    def __init__(
        self, demo: DemoBatch, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT, lesson: str | None = None
    ) -> None:
        self.demo = demo
        self.index = 0 if lesson is None else LESSONS.index(lesson_by_key(lesson))
        super().__init__(host, port, "ppg-viz lessons")
        self.view: PlaneView | None = None
        self.views_drawn = 0
        self._wanted = threading.Event()
        self._drawn = threading.Condition()
        self._stop = threading.Event()
        self._build()
        self.plane_scene = PlaneScene(self.server)
        # Not a daemon: it runs torch, and a daemon thread still inside torch when the
        # interpreter exits is torn down mid-call (std::terminate, exit code 134); stop() ends it.
        self._thread = threading.Thread(target=self._draw_loop, name="lesson-drawing")
        self._thread.start()
        self.request(reset_iteration=True)

    @property
    def lesson(self) -> Lesson:
        return LESSONS[self.index]

    # ---- the page ----------------------------------------------------------------------------

    def _build(self) -> None:
        gui = self.server.gui
        demo = self.demo
        gui.add_markdown(
            f"## ppg-viz lessons: the clipping quadrants\n{demo.samples} real samples of {demo.env} "
            f"(epoch {demo.epoch} of a PPG run), their policy iterations re-run as you change the bounds."
        )
        titles = tuple(f"{number + 1}. {lesson.title}" for number, lesson in enumerate(LESSONS))
        self.titles = titles
        self.lesson_input = gui.add_dropdown("lesson", titles, initial_value=titles[self.index])
        self.step_buttons = gui.add_button_group("", ("previous", "next"))
        self.heading = gui.add_markdown("")
        self.text = gui.add_markdown("")
        settings = demo.settings
        self.upper_input = gui.add_slider("u_b (drag)", min=0.01, max=1.0, step=0.01, initial_value=settings.upper)
        self.lower_input = gui.add_slider("l_b (drag)", min=-1.0, max=-0.01, step=0.01, initial_value=settings.lower)
        self.iteration_input = gui.add_slider("iteration", min=0, max=80, step=1, initial_value=80)
        self.caption = gui.add_markdown("")
        self.counts = gui.add_markdown("")
        self.plane = add_plane(
            gui,
            "advantage-policy plane: x = A-hat, y = d = log pi - log pi_old",
            PlaneLines.of_settings(PPG_CLIP, settings),
            highlight_label="PPO and PPG disagree",
        )
        self.count_curves = self._add_curves(gui, "counts per iteration")
        self.small_curves = self._add_curves(gui, "KL, objective and mean d per iteration")
        self.marks = gui.add_markdown("")
        self.message = gui.add_markdown("")
        self.lesson_input.on_update(lambda _: self.select(self.titles.index(self.lesson_input.value)))
        self.step_buttons.on_click(lambda event: self.step(-1 if event.target.value == "previous" else 1))
        self.upper_input.on_update(lambda _: self.request())
        self.lower_input.on_update(lambda _: self.request())
        self.iteration_input.on_update(lambda _: None if self._drawing_iteration else self.request())

    @staticmethod
    def _add_curves(gui, title: str):
        series = (uplot.Series(label="iteration"), uplot.Series(label="-"))
        return gui.add_uplot(
            (np.zeros(1), np.zeros(1)),
            series,
            title=title,
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            axes=(uplot.Axis(label="iteration"), uplot.Axis()),
            aspect=2.4,
        )

    # ---- actions -------------------------------------------------------------------------------

    def step(self, direction: int) -> None:
        """Previous (-1) or next (+1) lesson."""
        self.select(min(max(self.index + direction, 0), len(LESSONS) - 1))

    def select(self, index: int) -> None:
        """Show lesson ``index`` (0-based), as the dropdown does."""
        if index == self.index and self.view is not None:
            return
        self.index = index
        if self.lesson_input.value != self.titles[index]:
            self.lesson_input.value = self.titles[index]  # type: ignore[misc]  # viser 1.1's handles: mypy reads the inherited value setter as read-only
        self.request(reset_iteration=True)

    def request(self, *, reset_iteration: bool = False) -> None:
        """Ask the drawing thread for the current lesson, bounds and iteration."""
        if reset_iteration:
            self._reset_iteration = True
        self._wanted.set()

    @property
    def pending(self) -> bool:
        """Whether a request waits for the drawing thread (a newer view will be drawn)."""
        return self._wanted.is_set()

    def wait_drawn(self, count: int, timeout_secs: float = 30.0) -> bool:
        """Wait until ``count`` views have been drawn (tests use it)."""
        with self._drawn:
            return self._drawn.wait_for(lambda: self.views_drawn >= count, timeout=timeout_secs)

    _reset_iteration = True
    _drawing_iteration = False

    def _draw_loop(self) -> None:
        while not self._stop.is_set():
            if not self._wanted.wait(0.2):
                continue
            self._wanted.clear()
            reset, self._reset_iteration = self._reset_iteration, False
            lesson = self.lesson
            iteration = None if reset else int(self.iteration_input.value)
            try:
                view = lesson.view(
                    self.demo,
                    upper=float(self.upper_input.value),
                    lower=float(self.lower_input.value),
                    iteration=iteration,
                )
            except ValueError:  # an iteration the lesson does not show: its default instead
                view = lesson.view(self.demo, upper=float(self.upper_input.value), lower=float(self.lower_input.value))
            except SettingsError as error:  # Settings.validate()'s one wording
                self.message.content = f"**refused:** {error}"
                continue
            if self._stop.is_set():
                return  # computed while the page was stopping: nobody is left to draw for
            self.message.content = ""
            self.draw(lesson, view)

    def draw(self, lesson: Lesson, view: PlaneView) -> None:
        first, last = view.iteration_range
        self.iteration_input.disabled = first == last
        if (self.iteration_input.min, self.iteration_input.max) != (first, max(last, first + 1)):
            self.iteration_input.min, self.iteration_input.max = first, max(last, first + 1)
        if int(self.iteration_input.value) != view.iteration:
            # Our own change, which the view drawn now already shows: it requests no redraw
            # (viser calls the callback synchronously, here). A request that came from a
            # browser meanwhile (a second "next") stays pending.
            self._drawing_iteration = True
            try:
                self.iteration_input.value = view.iteration  # type: ignore[misc]  # viser 1.1's handles: mypy reads the inherited value setter as read-only
            finally:
                self._drawing_iteration = False
        # The number of the lesson drawn, which a click during its computation may have moved on from.
        self.heading.content = f"### {LESSONS.index(lesson) + 1} of {len(LESSONS)}: {lesson.title}"
        self.text.content = lesson.text
        self.caption.content = f"**{view.caption}**"
        counts = view.counts
        self.counts.content = (
            "| Q1 | Q2 | Q3 | Q4 | on axis | PPG clips (u_b / l_b) | PPO would clip |\n|---|---|---|---|---|---|---|\n"
            f"| {counts.q1} | {counts.q2} | {counts.q3} | {counts.q4} | {counts.axis} | "
            f"{counts.ppg_clip_upper} / {counts.ppg_clip_lower} | {counts.ppo_clip_upper} / {counts.ppo_clip_lower} |"
        )
        show_plane(self.plane, view.advantages, view.log_ratio, view_lines(view), view.disagree)
        self.plane_scene.show(view.advantages, view.log_ratio, view_lines(view), view.disagree)
        small = {name: curve for name, curve in view.curves.items() if name in _SMALL_CURVES}
        large = {name: curve for name, curve in view.curves.items() if name not in _SMALL_CURVES}
        target = view.marks.get("target_kl")
        if target is not None and small:
            small["target KL"] = np.full(max(len(curve) for curve in small.values()), target)
        self.count_curves = self._show_curves(self.count_curves, large, "counts per iteration")
        self.small_curves = self._show_curves(self.small_curves, small, "KL, objective and mean d per iteration")
        stop = view.marks.get("early_stop_iteration")
        self.marks.content = f"early stop (k1 > target) at iteration **{int(stop)}**" if stop is not None else ""
        self.view = view
        with self._drawn:
            self.views_drawn += 1
            self._drawn.notify_all()

    def _show_curves(self, handle, curves: dict[str, np.ndarray], title: str):
        """Show ``curves`` in ``handle``; a plot whose series change is made anew in its place
        (the page keeps the old x range when only the series of a plot are replaced)."""
        handle.visible = bool(curves)
        if not curves:
            return handle
        names = list(curves)
        series = [uplot.Series(label="iteration")]
        for number, name in enumerate(names):
            colour = css(KL_COLOURS["target"]) if name == "target KL" else _CURVE_COLOURS[number % len(_CURVE_COLOURS)]
            style = uplot.Series(
                label=_CURVE_LABELS.get(name, name),
                stroke=colour,
                width=2,
                points=uplot.Series_Points(show=len(curves[name]) < 3),
            )
            if name == "target KL":
                style["dash"] = (6, 4)
            series.append(style)
        data = curve_columns(*(curves[name] for name in names))
        if tuple(series) == tuple(handle.series):
            handle.data = data
            return handle
        order = handle.order
        handle.remove()
        return self.server.gui.add_uplot(
            data,
            tuple(series),
            title=title,
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            axes=(uplot.Axis(label="iteration"), uplot.Axis()),
            aspect=2.4,
            order=order,
        )

    def stop(self) -> None:
        """Stop drawing (a re-run in progress finishes first: torch must not be torn down mid-call), then the server."""
        self._stop.set()
        self._thread.join()
        stop_server(self.server)
