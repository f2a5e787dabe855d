"""The live view and the replay in a real browser: Debian's Chromium, driven by Playwright.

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

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?url=\S+)")

pytestmark = pytest.mark.skipif(
    shutil.which("chromium") is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make test installs it)",
)


def start(*args: str) -> tuple[subprocess.Popen[str], str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args],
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
    from app.palette import CLASS_COLOURS
    from ppg_core.objectives import PointClass

    total = 0
    for class_id in (PointClass.Q1, PointClass.Q2, PointClass.Q3, PointClass.Q4):
        colour = np.array(CLASS_COLOURS[class_id][:3], dtype=np.int16)
        total += int((np.abs(image.astype(np.int16) - colour).max(axis=-1) <= 12).sum())
    return total


def screenshot_of_viewer(url: str, name: str, *, wait_secs: float = 45.0, min_class_pixels: int = 200) -> np.ndarray:
    """Open the viewer, poll until the plane's points are drawn (or time runs out), keep a screenshot."""
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
        page = browser.new_page(viewport={"width": 1600, "height": 900})
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60_000)
        deadline = time.monotonic() + wait_secs
        while True:
            time.sleep(2.0)  # the wasm viewer needs 20-30 s on 2 cores to start and draw
            png = page.screenshot()
            image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
            if class_coloured_pixels(image) >= min_class_pixels or time.monotonic() > deadline:
                break
        time.sleep(2.0)
        page.screenshot(path=str(ARTIFACTS / f"{name}.png"))
        browser.close()
    return image


def assert_shows_the_plane(image: np.ndarray) -> None:
    colours = len(np.unique(image.reshape(-1, 3), axis=0))
    assert colours > 50, f"blank-looking canvas: {colours} colours"
    assert class_coloured_pixels(image) >= 200, "the plane's points are not drawn"


def test_live_view_of_a_training_run(tmp_path: Path) -> None:
    process, url = start(
        "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "60", "--steps-per-epoch", "1000", "--num-envs", "2",
        "--robot-every", "1", "--robot-frames", "20", "--no-open", "--out", str(tmp_path / "run"), "--port", "19876", "--web-port", "19090",
    )  # fmt: skip
    try:
        image = screenshot_of_viewer(url, "live_view")
        assert process.poll() is None, "still training while the page shows it"
    finally:
        stop(process)
    assert_shows_the_plane(image)


def test_replay_of_a_saved_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "2", "--steps-per-epoch", "400",
         "--num-envs", "2", "--no-viewer", "--robot-every", "1", "--robot-frames", "10", "--out", str(run)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    process, url = start("replay", str(run / "run.rrd"), "--no-open", "--port", "29876", "--web-port", "29090")
    try:
        image = screenshot_of_viewer(url, "replay")
    finally:
        stop(process)
    assert_shows_the_plane(image)
