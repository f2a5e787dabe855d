"""The replay, the control room and the lessons in a real browser: Debian's Chromium, driven by Playwright.

The live view of a training run is seen in Chromium in tests/test_faults.py, which then closes
its tabs (one training run and one browser for both: each costs a minute or more on 2 cores).

Screenshots are kept in test-artifacts/ for a person to look at.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from .conftest import free_port, port_flags

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # Compile rerun's wasm viewer function by function as it runs: its page shows in about half
    # the time (12 s against 20 s idle here; minutes on a loaded 2-core machine otherwise).
    "--js-flags=--wasm-lazy-compilation",
]
PAGE_TIMEOUT_MS = 90_000
"""Playwright's wait for a click or a screenshot: a software-rendered page on a busy 2-core
machine (the other test worker training beside it) takes longer than its default 30 s."""
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?url=\S+)")

pytestmark = [
    pytest.mark.skipif(
        shutil.which("chromium") is None and not os.environ.get("CI"),
        reason="Debian's chromium is not installed (make test installs it)",
    ),
    # One browser at a time: two software-rendered Chromiums on 2 cores starve each other
    # past Playwright's timeouts (make test runs pytest -n 2 --dist loadgroup).
    pytest.mark.xdist_group("browser"),
]


def start(*args: str) -> tuple[subprocess.Popen[str], str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 90
    assert process.stdout is not None
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line and process.poll() is not None:
            raise AssertionError(f"ppg-viz exited with {process.returncode} before printing a URL")
        match = URL.search(line)
        if match:
            return process, match.group(1)
    raise AssertionError("no URL printed")


def stop(process: subprocess.Popen[str]) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def class_coloured_pixels(image: np.ndarray) -> int:
    """Pixels drawn in one of the plane's quadrant colours (within a small tolerance)."""
    from ppg_core.plane import PointClass
    from ppg_viz.palette import CLASS_COLOURS

    total = 0
    for class_id in (PointClass.Q1, PointClass.Q2, PointClass.Q3, PointClass.Q4):
        colour = np.array(CLASS_COLOURS[class_id][:3], dtype=np.int16)
        total += int((np.abs(image.astype(np.int16) - colour).max(axis=-1) <= 12).sum())
    return total


def screenshot_of_viewer(
    url: str, name: str, *, wait_secs: float = 45.0, min_class_pixels: int = 200, then=None
) -> np.ndarray:
    """Open the viewer, poll until the plane's points are drawn (or time runs out), keep a
    screenshot; ``then(page, image)`` acts on the loaded page before it closes."""
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
        page = browser.new_page(viewport={"width": 1600, "height": 900})
        page.set_default_timeout(PAGE_TIMEOUT_MS)
        page.goto(url)
        page.wait_for_selector("canvas", timeout=180_000)
        deadline = time.monotonic() + wait_secs
        while True:
            time.sleep(2.0)  # the wasm viewer needs 20-30 s on 2 cores to start and draw
            png = page.screenshot()
            image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
            if class_coloured_pixels(image) >= min_class_pixels or time.monotonic() > deadline:
                break
        time.sleep(2.0)
        page.screenshot(path=str(ARTIFACTS / f"{name}.png"))
        if then is not None:
            then(page, image)
        browser.close()
    return image


def class_pixels(image: np.ndarray, class_id: int, tolerance: int = 12) -> np.ndarray:
    """Mask of the pixels drawn in one class's colour."""
    from ppg_viz.palette import CLASS_COLOURS

    colour = np.array(CLASS_COLOURS[class_id][:3], dtype=np.int16)
    return np.abs(image.astype(np.int16) - colour).max(axis=-1) <= tolerance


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
    mask[:, int(0.33 * width) :] = False  # the plane view is the left third; the rest is other views
    mask[: int(0.09 * height)] = mask[int(0.73 * height) :] = False  # tab bars and the time panel
    full = np.lib.stride_tricks.sliding_window_view(mask, (2, 2)).all(axis=(-1, -2))
    window = 2 * clearance + 2  # the 2x2 patch and its surroundings
    crowded = np.lib.stride_tricks.sliding_window_view(np.pad(others, clearance), (window, window)).any(axis=(-1, -2))
    full &= ~crowded[: full.shape[0], : full.shape[1]]
    ys, xs = np.nonzero(full)
    if xs.size == 0:
        return None
    middle = xs.size // 2
    return int(xs[middle]) + 1, int(ys[middle]) + 1


def select_points_and_read_the_panel(page, image: np.ndarray) -> None:
    """Click one point of two classes in the plane; each time the selection panel must show
    that point's class swatch (the colour of its class id), not the other's."""
    from ppg_core.plane import PointClass

    def shot() -> np.ndarray:
        return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))

    # The viewer may still be loading the file when the first cloud is drawn, and the time cursor
    # then moves on to a later epoch's cloud: pick dots only once the plane view holds still.
    plane = (slice(int(0.09 * image.shape[0]), int(0.73 * image.shape[0])), slice(0, int(0.33 * image.shape[1])))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        page.wait_for_timeout(2000)
        latest = shot()
        if np.array_equal(latest[plane], image[plane]):
            break
        image = latest
    panel = slice(int(0.74 * image.shape[1]), None)  # the selection panel, on the right
    # Not Q3: its blue is close to the viewer's own selection highlight.
    chosen = [(class_id, a_dot_of(image, class_id)) for class_id in (PointClass.Q4, PointClass.Q1, PointClass.Q2)]
    chosen = [(class_id, dot) for class_id, dot in chosen if dot is not None][:2]
    assert len(chosen) == 2, "fewer than two classes drawn with a whole dot"
    for (class_id, (x, y)), (other, _) in zip(chosen, chosen[::-1], strict=True):
        page.keyboard.press("Escape")  # clear the previous selection
        for attempt in range(3):  # the software-rasterised viewer can drop a click while it draws a slow frame
            if attempt:  # pick the dot again from what is drawn now
                page.keyboard.press("Escape")
                x, y = a_dot_of(shot(), class_id) or (x, y)
            page.mouse.move(x - 4, y)
            page.wait_for_timeout(300)
            page.mouse.move(x, y)
            page.wait_for_timeout(1000)
            # One instant click: a press held across frames reads as the start of a drag, not a click.
            page.mouse.click(x, y)
            page.wait_for_timeout(2500)
            after = shot()
            swatch, wrong = (
                int(class_pixels(after[:, panel], class_id).sum()),
                int(class_pixels(after[:, panel], other).sum()),
            )
            if swatch >= 20 and wrong < 20:
                break
        page.screenshot(path=str(ARTIFACTS / f"replay_selected_class_{class_id}.png"))
        assert swatch >= 20 and wrong < 20, (
            f"after clicking a class-{class_id} point at ({x}, {y}) the selection panel shows {swatch} pixels "
            f"of its colour and {wrong} of class {other}'s"
        )


def robot_pixels(image: np.ndarray) -> int:
    """Saturated pixels: the robot's coloured parts, on the scene's white and grey background."""
    spread = image.max(axis=-1).astype(np.int16) - image.min(axis=-1)
    return int((spread > 60).sum())


def assert_shows_the_plane(image: np.ndarray) -> None:
    colours = len(np.unique(image.reshape(-1, 3), axis=0))
    assert colours > 50, f"blank-looking canvas: {colours} colours"
    assert class_coloured_pixels(image) >= 200, "the plane's points are not drawn"


def test_replay_of_a_saved_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "ppg_viz.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "2", "--steps-per-epoch", "400",
         "--num-envs", "2", "--no-viewer", "--robot-every", "1", "--robot-frames", "10", "--out", str(run),
         *port_flags("--control-port")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    process, url = start("replay", str(run / "run.rrd"), "--no-open", *port_flags("--port", "--web-port"))
    try:
        image = screenshot_of_viewer(url, "replay", then=select_points_and_read_the_panel)
    finally:
        stop(process)
    assert_shows_the_plane(image)


@pytest.mark.slow  # a minute; tests/test_sb3.py checks what the file holds, the replay test above the viewer
def test_replay_of_a_stable_baselines3_run(tmp_path: Path) -> None:
    """An SB3 PPO run recorded by the callback replays with the live view's layout: PPO's lines,
    PPG's faint, the quadrant colours."""
    sb3 = pytest.importorskip("stable_baselines3")
    from ppg_viz.sb3 import PlaneCallback

    model = sb3.PPO("MlpPolicy", "Pendulum-v1", n_steps=256, batch_size=64, n_epochs=4, learning_rate=3e-3, seed=0,
                    device="cpu")  # fmt: skip
    model.learn(512, callback=PlaneCallback(tmp_path / "sb3"))
    process, url = start("replay", str(tmp_path / "sb3" / "run.rrd"), "--no-open", *port_flags("--port", "--web-port"))
    try:
        image = screenshot_of_viewer(url, "replay-sb3")
    finally:
        stop(process)
    assert_shows_the_plane(image)


CONTROL_URL = re.compile(r"control room: (http://127\.0\.0\.1:\d+/)")


@pytest.mark.slow  # 1.5-2 minutes on 2 cores; tests/test_control_room.py drives the same page's server in-process
def test_control_room_steers_a_live_run_from_two_browsers(tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    process = subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "400",
         "--steps-per-epoch", "400", "--num-envs", "2", "--no-viewer", "--robot-every", "1", "--robot-frames", "30",
         "--control-port", str(free_port()),
         "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        assert process.stdout is not None
        url = None
        deadline = time.monotonic() + 90
        while url is None and time.monotonic() < deadline:
            match = CONTROL_URL.search(process.stdout.readline())
            url = match.group(1) if match else None
        assert url is not None, "no control room URL printed"
        ARTIFACTS.mkdir(exist_ok=True)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
            first, second = browser.new_page(viewport={"width": 1400, "height": 1000}), browser.new_page()
            for page in (first, second):
                page.set_default_timeout(PAGE_TIMEOUT_MS)
            first.goto(url)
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
            scene = np.asarray(Image.open(io.BytesIO(first.screenshot())).convert("RGB"))[:, :900]
            assert robot_pixels(scene) > 500, "no robot in the 3D scene"
            # The what-if lab loads the first kept epoch as soon as the run has written one.
            first.get_by_role("button", name="resume").click()
            first.get_by_text("what-if lab", exact=True).first.click(force=True)
            expect(first.get_by_text("record reproduced").first).to_be_visible(timeout=90_000)
            first.get_by_role("button", name="re-run the epoch").click()
            expect(first.get_by_text("re-ran").first).to_be_visible(timeout=60_000)
            first.screenshot(path=str(ARTIFACTS / "whatif_lab.png"), full_page=True)
            browser.close()
        assert process.poll() is None, "the run goes on after a refused value"
    finally:
        stop(process)
    events = (tmp_path / "run" / "events.jsonl").read_text() if (tmp_path / "run" / "events.jsonl").exists() else ""
    assert '"kind": "control"' not in events, "the refused bound was never applied"


@pytest.mark.slow  # 1.5 minutes on 2 cores; tests/test_demo.py and test_lessons.py check the lessons in-process
def test_lesson_page_teaches(tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    process = subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", "demo", "--no-open", "--port", str(free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        assert process.stdout is not None
        match = re.search(r"lessons: (http://127\.0\.0\.1:\d+/)", process.stdout.readline())
        assert match is not None, "no lesson URL printed"
        ARTIFACTS.mkdir(exist_ok=True)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
            page = browser.new_page(viewport={"width": 1500, "height": 2400})
            page.set_default_timeout(PAGE_TIMEOUT_MS)
            page.goto(match.group(1))
            expect(page.get_by_text("1 of 6: The four quadrants").first).to_be_visible(timeout=60_000)
            expect(page.get_by_text("PPG iteration 80: Q1").first).to_be_visible(timeout=60_000)
            # viser fades a new scene in (about 2 s with a GPU, several in software WebGL): wait for
            # the class colours themselves rather than a fixed time.
            deadline = time.monotonic() + 45
            while True:
                image = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))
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
            browser.close()
    finally:
        stop(process)
