"""The replay, the control room and the lessons in a real browser: Debian's Chromium, driven by
Playwright (tests/conftest.py opens the pages).

The live view of a training run is seen in Chromium in tests/test_faults.py, which then closes
its tabs (one training run and one browser for both: each costs a minute or more on 2 cores);
tests/test_whole_picture.py opens every other view on its whole run.

Screenshots are kept in test-artifacts/ for a person to look at.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ppg_viz.palette import CLIP_LINE, OBJECTIVE_COLOURS

from .conftest import (
    ARTIFACTS,
    PAGE_TIMEOUT_MS,
    WHOLE_RUN,
    assert_curve_spans,
    assert_shows_the_plane,
    chromium_page,
    class_coloured_pixels,
    class_pixels,
    colour_mask,
    curve_spans,
    free_port,
    needs_chromium,
    port_flags,
    run_panel,
    screenshot,
    start_ppg_viz,
    stop_group,
    wait_until_drawn,
)

pytestmark = [
    needs_chromium,
    # One browser at a time: two software-rendered Chromiums on 2 cores starve each other
    # past Playwright's timeouts (make test runs pytest -n 2 --dist loadgroup).
    pytest.mark.xdist_group("browser"),
]

PLANE_FRACTION = 0.35
"""The left part of the page that lies in the plane view, with the selection panel open too."""


def a_dot_of(image: np.ndarray, class_id: int, *, clearance: int = 5) -> tuple[int, int] | None:
    """The centre (x, y) of a 2x2 patch of one class's colour inside the plane view, with no dot of
    another class and no dark line within ``clearance`` pixels (a click there picks this point), or None.

    The dots are about 3 pixels wide and antialiased, hence the looser colour tolerance."""
    from ppg_viz.palette import CLASS_COLOURS

    mask = class_pixels(image, class_id, tolerance=30)
    others = image.max(axis=-1) < 160  # axes, ticks, clip lines and labels: a click there may pick them
    for other in CLASS_COLOURS:
        if other != class_id:
            others |= class_pixels(image, other, tolerance=30)
    height, width = mask.shape
    mask[:, int(PLANE_FRACTION * width) :] = False  # the plane view is on the left; the rest is other views
    mask[: int(0.08 * height)] = mask[int(0.95 * height) :] = False  # tab bars and the time panel
    full = np.lib.stride_tricks.sliding_window_view(mask, (2, 2)).all(axis=(-1, -2))
    window = 2 * clearance + 2  # the 2x2 patch and its surroundings
    crowded = np.lib.stride_tricks.sliding_window_view(np.pad(others, clearance), (window, window)).any(axis=(-1, -2))
    full &= ~crowded[: full.shape[0], : full.shape[1]]
    ys, xs = np.nonzero(full)
    if xs.size == 0:
        return None
    middle = xs.size // 2
    return int(xs[middle]) + 1, int(ys[middle]) + 1


def open_the_selection_panel(page) -> None:  # type: ignore[no-untyped-def]
    """Click the top bar's right-panel button, as a person who wants a point's details does (the
    layout keeps the panel shut: at 1280 pixels it would take a quarter of the width)."""
    width = page.viewport_size["width"]
    page.mouse.click(width - 24, 18)
    page.wait_for_timeout(2000)


def select_points_and_read_the_panel(page, image: np.ndarray) -> None:  # type: ignore[no-untyped-def]
    """Open the selection panel, click one point of two classes in the plane; each time the panel
    must show that point's class swatch (the colour of its class id), not the other's."""
    from ppg_core.plane import PointClass

    open_the_selection_panel(page)
    image = screenshot(page)
    # The viewer may still be loading the file when the first cloud is drawn, and the time cursor
    # then moves on to a later epoch's cloud: pick dots only once the plane view holds still.
    plane = (
        slice(int(0.08 * image.shape[0]), int(0.95 * image.shape[0])),
        slice(0, int(PLANE_FRACTION * image.shape[1])),
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        page.wait_for_timeout(2000)
        latest = screenshot(page)
        if np.array_equal(latest[plane], image[plane]):
            break
        image = latest
    panel = slice(int(0.82 * image.shape[1]), None)  # the selection panel, on the right
    # Not Q3: its blue is close to the viewer's own selection highlight.
    chosen = [(class_id, a_dot_of(image, class_id)) for class_id in (PointClass.Q4, PointClass.Q1, PointClass.Q2)]
    chosen = [(class_id, dot) for class_id, dot in chosen if dot is not None][:2]
    assert len(chosen) == 2, "fewer than two classes drawn with a whole dot"
    for (class_id, (x, y)), (other, _) in zip(chosen, chosen[::-1], strict=True):
        page.keyboard.press("Escape")  # clear the previous selection
        for attempt in range(3):  # the software-rasterised viewer can drop a click while it draws a slow frame
            if attempt:  # pick the dot again from what is drawn now
                page.keyboard.press("Escape")
                x, y = a_dot_of(screenshot(page), class_id) or (x, y)
            page.mouse.move(x - 4, y)
            page.wait_for_timeout(300)
            page.mouse.move(x, y)
            page.wait_for_timeout(1000)
            # One instant click: a press held across frames reads as the start of a drag, not a click.
            page.mouse.click(x, y)
            page.wait_for_timeout(2500)
            after = screenshot(page)
            swatch, wrong = (
                int(class_pixels(after[:, panel], class_id).sum()),
                int(class_pixels(after[:, panel], other).sum()),
            )
            if swatch >= 20 and wrong < 20:
                break
        screenshot(page, f"replay_selected_class_{class_id}")
        assert swatch >= 20 and wrong < 20, (
            f"after clicking a class-{class_id} point at ({x}, {y}) the selection panel shows {swatch} pixels "
            f"of its colour and {wrong} of class {other}'s"
        )


def robot_pixels(image: np.ndarray) -> int:
    """Saturated pixels: the robot's coloured parts, on the scene's white and grey background."""
    spread = image.max(axis=-1).astype(np.int16) - image.min(axis=-1)
    return int((spread > 60).sum())


def label_columns(image: np.ndarray, plane: tuple[slice, slice], colour: tuple[int, ...]) -> np.ndarray:
    """Columns of the plane view where its label's text is drawn (in the room above the axes)."""
    rows, columns = plane
    band = slice(rows.start, rows.start + (rows.stop - rows.start) * 15 // 100)
    return np.nonzero(colour_mask(image[band, columns], colour, tolerance=40).sum(axis=0) >= 1)[0]


def test_replay_opens_on_the_whole_run_and_a_clicked_point_shows_its_class(tmp_path: Path) -> None:
    """Replay of a 26-epoch run: at 1600x900 the objective's curve runs from the first snapshot to
    the last; at 1280x800 too, and at an epoch whose cloud run.rrd does not keep, the plane's
    label (two lines, saying whose points it draws) fits its panel; a clicked point's class shows
    in the selection panel."""
    run = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "ppg_viz.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", *WHOLE_RUN, "--no-viewer",
         "--robot-every", "5", "--robot-frames", "10", "--out", str(run), *port_flags("--control-port")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    process, url = start_ppg_viz("replay", str(run / "run.rrd"), "--no-open", *port_flags("--port", "--web-port"))
    red = OBJECTIVE_COLOURS["all"]
    try:
        with chromium_page(url) as page:

            def drawn(image: np.ndarray) -> bool:
                return class_coloured_pixels(image) >= 200 and curve_spans(run_panel(image, "objective"), red)(image)

            image = wait_until_drawn(page, drawn, timeout_secs=90)
            screenshot(page, "replay")
            assert_shows_the_plane(image)
            assert_curve_spans(image, run_panel(image, "objective"), red, "L (1600x900)")
            page.set_viewport_size({"width": 1280, "height": 800})
            page.wait_for_timeout(2000)
            page.mouse.click(0.6 * 1280, 800 - 14)  # on the time scrubber: about epoch 13, whose cloud is not kept
            image = wait_until_drawn(
                page, lambda image: label_columns(image, run_panel(image, "plane"), CLIP_LINE).size > 100
            )
            screenshot(page, "replay_1280x800")
            assert_curve_spans(image, run_panel(image, "objective"), red, "L (1280x800)")
            plane = run_panel(image, "plane")
            columns, width = label_columns(image, plane, CLIP_LINE), plane[1].stop - plane[1].start
            assert columns.size > 100, "no label above the plane at an epoch without a kept cloud"
            assert columns.min() >= 4 and columns.max() < width - 4, (
                f"the label runs from column {columns.min()} to {columns.max()} of the plane's {width}"
            )
            select_points_and_read_the_panel(page, image)
    finally:
        stop_group(process)


@pytest.mark.slow  # a minute; tests/test_sb3.py checks what the file holds, the replay test above the viewer
def test_replay_of_a_stable_baselines3_run(tmp_path: Path) -> None:
    """An SB3 PPO run recorded by the callback replays with the live view's layout: PPO's lines,
    PPG's faint, the quadrant colours."""
    sb3 = pytest.importorskip("stable_baselines3")
    from ppg_viz.sb3 import PlaneCallback

    model = sb3.PPO("MlpPolicy", "Pendulum-v1", n_steps=256, batch_size=64, n_epochs=4, learning_rate=3e-3, seed=0,
                    device="cpu")  # fmt: skip
    model.learn(512, callback=PlaneCallback(tmp_path / "sb3"))
    process, url = start_ppg_viz(
        "replay", str(tmp_path / "sb3" / "run.rrd"), "--no-open", *port_flags("--port", "--web-port")
    )
    try:
        with chromium_page(url) as page:
            image = wait_until_drawn(page, lambda image: class_coloured_pixels(image) >= 200, timeout_secs=45)
            screenshot(page, "replay-sb3")
    finally:
        stop_group(process)
    assert_shows_the_plane(image)


CONTROL_URL = re.compile(r"control room: (http://127\.0\.0\.1:\d+/)")
LESSON_URL = re.compile(r"lessons: (http://127\.0\.0\.1:\d+/)")


@pytest.mark.slow  # 1.5-2 minutes on 2 cores; tests/test_control_room.py drives the same page's server in-process
def test_control_room_steers_a_live_run_from_two_browsers(tmp_path: Path) -> None:
    from playwright.sync_api import expect

    process, url = start_ppg_viz(
        "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "400", "--steps-per-epoch", "400",
        "--num-envs", "2", "--no-viewer", "--robot-every", "1", "--robot-frames", "30",
        "--control-port", str(free_port()), "--out", str(tmp_path / "run"), url=CONTROL_URL,
    )  # fmt: skip
    try:
        with chromium_page(url, width=1400, height=1000) as first:
            second = first.context.browser.new_page()
            second.set_default_timeout(PAGE_TIMEOUT_MS)
            second.goto(url)
            expect(first.get_by_text("InvertedPendulumBulletEnv-v0").first).to_be_visible(timeout=60_000)
            expect(first.get_by_text("clipped upper").first).to_be_visible(timeout=60_000)
            first.locator("canvas").first.wait_for(timeout=30_000)
            # Pausing in one browser shows in the other. Pause first: while the run goes on the
            # panel re-lays itself out a few times a second (new epochs, counts), so an element may
            # never hold still long enough for Playwright's actionability checks.
            first.bring_to_front()
            first.get_by_role("button", name="pause").click(force=True)
            expect(second.get_by_text("status: paused").first).to_be_visible(timeout=15_000)
            # A bound of the wrong sign is refused in the page, and nothing is applied.
            # viser breaks "u_b" with a <wbr>: find the innermost element holding the label text.
            label = "upper bound (> 0)"
            field = first.locator(
                f"xpath=//*[contains(., '{label}') and not(*[contains(., '{label}')])]/following::input[1]"
            )
            field.fill("-0.5")
            field.press("Enter")
            first.get_by_role("button", name="apply").click()
            expect(first.get_by_text("refused, nothing changed").first).to_be_visible(timeout=15_000)
            first.screenshot(path=str(ARTIFACTS / "control_room.png"), full_page=True)
            # The robot is drawn in the 3D scene from its body poses (the panel covers the right side).
            scene = screenshot(first)[:, :900]
            assert robot_pixels(scene) > 500, "no robot in the 3D scene"
            # The what-if lab loads the first kept epoch as soon as the run has written one.
            first.get_by_role("button", name="resume").click()
            first.get_by_text("what-if lab", exact=True).first.click(force=True)
            expect(first.get_by_text("record reproduced").first).to_be_visible(timeout=90_000)
            first.get_by_role("button", name="re-run the epoch").click()
            expect(first.get_by_text("re-ran").first).to_be_visible(timeout=60_000)
            first.screenshot(path=str(ARTIFACTS / "whatif_lab.png"), full_page=True)
        assert process.poll() is None, "the run goes on after a refused value"
    finally:
        stop_group(process)
    events = (tmp_path / "run" / "events.jsonl").read_text() if (tmp_path / "run" / "events.jsonl").exists() else ""
    assert '"kind": "control"' not in events, "the refused bound was never applied"


@pytest.mark.slow  # 1.5 minutes on 2 cores; tests/test_demo.py and test_lessons.py check the lessons in-process
def test_lesson_page_teaches(tmp_path: Path) -> None:
    from playwright.sync_api import expect

    process, url = start_ppg_viz("demo", "--no-open", "--port", str(free_port()), url=LESSON_URL)
    try:
        with chromium_page(url, width=1500, height=2400) as page:
            expect(page.get_by_text("1 of 6: The four quadrants").first).to_be_visible(timeout=60_000)
            expect(page.get_by_text("PPG iteration 80: Q1").first).to_be_visible(timeout=60_000)
            # viser fades a new scene in (about 2 s with a GPU, several in software WebGL): wait for
            # the class colours themselves rather than a fixed time.
            deadline = time.monotonic() + 45
            while True:
                image = screenshot(page)
                drawn = class_coloured_pixels(image) >= 200 and class_coloured_pixels(image[:, :1000]) >= 2000
                if drawn or time.monotonic() > deadline:
                    break
                page.wait_for_timeout(1000)
            assert class_coloured_pixels(image) >= 200, "the lesson's plane is not drawn"
            assert class_coloured_pixels(image[:, :1000]) >= 2000, "the large plane in the 3D canvas is not drawn"
            page.screenshot(path=str(ARTIFACTS / "lesson.png"))
            page.get_by_role("button", name="next").click()
            expect(page.get_by_text("2 of 6: Iteration 0").first).to_be_visible(timeout=30_000)
            expect(page.get_by_text("4000 of 4000 samples on the axis").first).to_be_visible(timeout=30_000)
            for _ in range(2):
                page.get_by_role("button", name="next").click()
            expect(page.get_by_text("4 of 6: PPG iterations").first).to_be_visible(timeout=30_000)
            caption = re.compile(r"PPG iteration 80 of 80: (\d+) samples clipped")
            expect(page.get_by_text(caption).first).to_be_visible(timeout=30_000)
            before = int(caption.search(page.get_by_text(caption).first.inner_text()).group(1))
            # Dragging u_b (here: typing into the slider's box) re-runs the iterations under it.
            label = "u_b (drag)"
            box = page.locator(
                f"xpath=//*[contains(., '{label}') and not(*[contains(., '{label}')])]"
                "/following::input[not(@type='hidden')][1]"
            )
            box.fill("0.05")
            box.press("Enter")
            expect(page.get_by_text(caption).first).not_to_have_text(re.compile(rf": {before} samples"), timeout=30_000)
            after = int(caption.search(page.get_by_text(caption).first.inner_text()).group(1))
            assert after > before, f"u_b 0.05 clips {after}, u_b 0.2 clipped {before}"
            expect(page.get_by_text("PPG clips (u_b / l_b)").first).to_be_visible()
            page.screenshot(path=str(ARTIFACTS / "lesson_ppg_iterations.png"))
    finally:
        stop_group(process)
