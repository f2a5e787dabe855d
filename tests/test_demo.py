"""``ppg-viz demo``: the lesson page on a real viser server, driven through its widgets."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from ppg_core.plane import plane_counts
from ppg_viz.lessons import LESSONS, load_demo_batch
from ppg_viz.lessons.page import DemoRoom
from ppg_viz.serving import port_is_free, wait_for_port_free

from .conftest import free_port


@pytest.fixture(scope="module")
def room():
    room = DemoRoom(load_demo_batch(), port=free_port())
    try:
        assert room.wait_drawn(1)
        yield room
    finally:
        room.stop()
    assert wait_for_port_free("127.0.0.1", room.port)


def redraw(room: DemoRoom, change) -> None:
    drawn = room.views_drawn
    change()
    assert room.wait_drawn(drawn + 1), "the page did not redraw"
    # a slider change may land while a view is being drawn: let the newest one finish
    while room.pending:
        assert room.wait_drawn(room.views_drawn + 1)


def test_starts_at_the_first_lesson_and_steps_through_all(room: DemoRoom) -> None:
    assert not port_is_free("127.0.0.1", room.port)
    assert room.lesson.key == "quadrants" and "1 of 6" in room.heading.content
    for number, lesson in enumerate(LESSONS[1:], start=2):
        redraw(room, lambda: room.step(+1))
        assert room.lesson is lesson and f"{number} of {len(LESSONS)}" in room.heading.content
        assert room.lesson_input.value.startswith(f"{number}.")
    redraw(room, lambda: room.select(1))
    view = room.view
    assert view is not None and room.lesson.key == "iteration-0"
    assert view.counts.axis == room.demo.samples and f"| {room.demo.samples} |" in room.counts.content
    assert room.iteration_input.disabled, "iteration 0 is one snapshot"


def test_dragging_a_bound_changes_the_counts_on_the_page(room: DemoRoom) -> None:
    redraw(room, lambda: room.select(3))  # ppg-iterations
    assert room.lesson.key == "ppg-iterations"
    redraw(room, lambda: setattr(room.iteration_input, "value", 40))
    wide = room.view.counts.ppg_clip_upper
    redraw(room, lambda: setattr(room.upper_input, "value", 0.05))
    assert room.view.iteration == 40 and room.view.upper == 0.05
    tight = room.view.counts.ppg_clip_upper
    assert tight != wide, f"u_b 0.05 clips {tight}, u_b 0.2 clips {wide}"
    # The re-run's own cloud counted under the old bound: the tighter one clips more of it.
    same_cloud = plane_counts(room.view.advantages, room.view.log_ratio, upper=0.2, lower=-0.2, clip_ratio=0.2)
    assert tight > same_cloud.ppg_clip_upper
    assert f"{tight} / " in room.counts.content
    redraw(room, lambda: setattr(room.upper_input, "value", 0.2))


def test_a_click_while_a_lesson_is_computed_is_not_lost(room: DemoRoom, monkeypatch) -> None:
    """A second "next" that lands while the first one's lesson is computed: the page ends on
    the lesson after it, its number and title agreeing."""
    redraw(room, lambda: room.select(1))  # iteration-0
    one_step, after = LESSONS[2], LESSONS[3]
    plain_view = type(one_step).view
    clicks: list[str] = []

    def view_with_a_click_inside(lesson, *args, **kwargs):
        if lesson is one_step and not clicks:
            clicks.append(lesson.key)
            room.step(+1)  # the second click, during this computation
        return plain_view(lesson, *args, **kwargs)

    monkeypatch.setattr(type(one_step), "view", view_with_a_click_inside)
    room.step(+1)
    deadline = time.monotonic() + 30
    while not (room.view is not None and room.view.caption.startswith("PPG iteration") and not room.pending):
        assert time.monotonic() < deadline, f"the page stayed at {room.heading.content!r}"
        room.wait_drawn(room.views_drawn + 1, timeout_secs=1.0)
    assert clicks == [one_step.key] and room.lesson is after
    assert room.heading.content == f"### 4 of {len(LESSONS)}: {after.title}"


def test_the_ppo_lesson_marks_where_the_rules_disagree(room: DemoRoom) -> None:
    redraw(room, lambda: room.select(4))
    view = room.view
    assert room.lesson.key == "ppo-vs-ppg" and view.disagree is not None
    marked = room.plane.data[-1]
    assert int((marked == marked).sum()) == int(view.disagree.sum()) > 0  # NaN != NaN: counts the marked points


def test_list_and_a_bad_lesson_from_the_command_line() -> None:
    listing = subprocess.run([sys.executable, "-m", "ppg_viz.cli", "demo", "--list"], capture_output=True, text=True)
    assert listing.returncode == 0
    assert [line.split(":")[0] for line in listing.stdout.splitlines()] == [lesson.key for lesson in LESSONS]
    bad = subprocess.run([sys.executable, "-m", "ppg_viz.cli", "demo", "--lesson", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--list" in bad.stderr
