"""``ppg-viz demo``: the lesson page on a real viser server, driven through its widgets."""

from __future__ import annotations

import subprocess
import sys

import pytest

from app.demo import DemoRoom
from app.lessons import LESSONS, load_demo_batch
from app.viewer import port_is_free, wait_for_port_free


@pytest.fixture(scope="module")
def room():
    room = DemoRoom(load_demo_batch(), port=18900)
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
    while room._wanted.is_set():
        assert room.wait_drawn(room.views_drawn + 1)


def test_starts_at_the_first_lesson_and_steps_through_all(room: DemoRoom) -> None:
    assert not port_is_free("127.0.0.1", room.port)
    assert room.lesson.key == "quadrants" and "1 of 6" in room.heading.content
    for number, lesson in enumerate(LESSONS[1:], start=2):
        redraw(room, lambda: room.step(+1))
        assert room.lesson is lesson and f"{number} of {len(LESSONS)}" in room.heading.content
        assert room.lesson_input.value.startswith(f"{number}.")
    redraw(room, lambda: room._select(1))
    view = room.view
    assert view is not None and room.lesson.key == "iteration-0"
    assert view.counts.axis == room.demo.samples and f"| {room.demo.samples} |" in room.counts.content
    assert room.iteration_input.disabled, "iteration 0 is one snapshot"


def test_dragging_a_bound_changes_the_counts_on_the_page(room: DemoRoom) -> None:
    redraw(room, lambda: room._select(3))  # ppg-iterations
    assert room.lesson.key == "ppg-iterations"
    redraw(room, lambda: setattr(room.iteration_input, "value", 40))
    wide = room.view.counts.ppg_clip_upper
    redraw(room, lambda: setattr(room.upper_input, "value", 0.05))
    assert room.view.iteration == 40 and room.view.upper == 0.05
    tight = room.view.counts.ppg_clip_upper
    assert tight > wide, f"u_b 0.05 clips {tight}, u_b 0.2 clips {wide}"
    assert f"{tight} / " in room.counts.content
    redraw(room, lambda: setattr(room.upper_input, "value", 0.2))


def test_the_ppo_lesson_marks_where_the_rules_disagree(room: DemoRoom) -> None:
    redraw(room, lambda: room._select(4))
    view = room.view
    assert room.lesson.key == "ppo-vs-ppg" and view.disagree is not None
    marked = room.plane.data[-1]
    assert int((marked == marked).sum()) == int(view.disagree.sum()) > 0  # NaN != NaN: counts the marked points


def test_list_and_a_bad_lesson_from_the_command_line() -> None:
    listing = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--list"], capture_output=True, text=True)
    assert listing.returncode == 0
    assert [line.split(":")[0] for line in listing.stdout.splitlines()] == [lesson.key for lesson in LESSONS]
    bad = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--lesson", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--list" in bad.stderr
