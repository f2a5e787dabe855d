"""Re-make the README's pictures of the pages from the pages as they are now, in Debian's Chromium.

Each picture is a screenshot of a real page served by a real command, never drawn by hand:

- ``assets/live_view.png``: rerun's live view of ``ppg-viz train --env InvertedPendulumBulletEnv-v0``
  (1600x900, once the run has trained its :attr:`Args.live_epochs` epochs);
- ``assets/control_room.png`` and ``assets/whatif_lab.png``: the control room of an
  ``AntBulletEnv-v0`` run (1500x950), and its what-if lab's panel after re-running epoch 0 as
  PPG-NCLIP without a KL target;
- ``assets/lesson.png``: the first lesson of ``ppg-viz demo`` (1500x950).

The plane's figure and SB3's have scripts of their own (``plane_figure.py``, ``sb3_figure.py``).
About ten minutes on 2 cores, most of it training (each page draws in software)::

    python docs/view_pictures.py                    # all four, into assets/
    python docs/view_pictures.py --only lesson --out /tmp/pictures
"""

from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import tyro

from ppg_viz.serving import stop_process_group

Picture = Literal["live_view", "control_room", "lesson"]
"""``control_room`` makes whatif_lab.png too (the same page)."""

CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]  # fmt: skip
"""Headless Chromium on a machine without a GPU: software WebGL (never WebGPU: it crashes on SwiftShader)."""
VIEWER_URL = re.compile(r"live view: (http://127\.0\.0\.1:\d+/\?url=\S+)")
CONTROL_URL = re.compile(r"control room: (http://127\.0\.0\.1:\d+/)")
LESSON_URL = re.compile(r"lessons: (http://127\.0\.0\.1:\d+/)")


@dataclass(frozen=True)
class Args:
    """Re-make the README's screenshots of the live view, the control room, the what-if lab and a lesson."""

    out: Path = Path("assets")
    """Where the PNGs go."""
    only: tuple[Picture, ...] = ("live_view", "control_room", "lesson")
    """Which pictures to make."""
    live_epochs: int = 40
    """Epochs the live run trains (about 2 s each): long enough for a learning curve, past the 2,000
    snapshots beyond which rerun's own time axis would show only a part of it."""


@contextlib.contextmanager
def serving(*args: str, url: re.Pattern[str]) -> Iterator[tuple[str, Path]]:
    """``ppg-viz ARGS`` in a process group of its own, in a fresh folder; yields the address it
    prints that ``url`` matches and the folder, and stops the group at the end."""
    with tempfile.TemporaryDirectory(prefix="ppg-viz-pictures-") as folder:
        process = subprocess.Popen(
            [sys.executable, "-m", "ppg_viz.cli", *args, "--no-open"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, cwd=folder,
        )  # fmt: skip
        try:
            assert process.stdout is not None
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                line = process.stdout.readline()
                if not line and process.poll() is not None:
                    raise SystemExit(f"ppg-viz {' '.join(args)} exited with {process.returncode}")
                if match := url.search(line):
                    threading.Thread(target=process.stdout.read, daemon=True).start()  # never a full pipe
                    yield match.group(1), Path(folder)
                    return
            raise SystemExit(f"ppg-viz {' '.join(args)} printed no address in 120 s")
        finally:
            stop_process_group(process)


@contextlib.contextmanager
def page_at(url: str, width: int, height: int) -> Iterator[Any]:
    """A Chromium page at ``url``, once its canvas is there."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(120_000)
            page.goto(url)
            page.wait_for_selector("canvas", timeout=180_000)
            yield page
        finally:
            browser.close()


def dismiss_notifications(page: Any) -> None:
    """Close viser's notices (its "software WebGL" warning on a machine without a GPU): they cover the scene."""
    with contextlib.suppress(Exception):
        notice = page.get_by_text("Software WebGL rendering detected").first
        notice.wait_for(timeout=10_000)
        notice.locator("xpath=ancestor::*[.//button][1]//button").first.click(timeout=5000)


def epochs_done(run_dir: Path) -> int:
    progress = run_dir / "progress.csv"
    return max(len(progress.read_text().splitlines()) - 1, 0) if progress.exists() else 0


def wait_for_epochs(run_dir: Path, epochs: int) -> None:
    deadline = time.monotonic() + 60 + 10 * epochs
    while epochs_done(run_dir) < epochs:
        if time.monotonic() > deadline:
            raise SystemExit(f"{run_dir} trained {epochs_done(run_dir)} of {epochs} epochs in time")
        time.sleep(2)


def settle(page: Any, secs: float = 30.0) -> None:
    """Wait until two screenshots 3 s apart are alike (a software-drawn page has drawn what it
    has), or ``secs``."""
    deadline, last = time.monotonic() + secs, b""
    while time.monotonic() < deadline:
        page.wait_for_timeout(3000)
        shot = page.screenshot()
        if shot == last:
            return
        last = shot


def live_view(args: Args) -> None:
    # The run ends and its view stays up: the page draws the whole run and then holds still.
    run = ["train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", str(args.live_epochs), "--out", "run",
           "--no-control-room", "--port", "19876", "--web-port", "19090", "--serve-secs", "900"]  # fmt: skip
    with serving(*run, url=VIEWER_URL) as (url, folder):
        wait_for_epochs(folder / "run", args.live_epochs)
        with page_at(url, 1600, 900) as page:
            page.wait_for_timeout(20_000)  # the page receives the run so far
            settle(page, secs=90)
            page.screenshot(path=str(args.out / "live_view.png"))


def control_room(args: Args) -> None:
    run = ["train", "--env", "AntBulletEnv-v0", "--epochs", "400", "--no-viewer", "--out", "run",
           "--control-port", "18080"]  # fmt: skip
    with serving(*run, url=CONTROL_URL) as (url, folder):
        wait_for_epochs(folder / "run", 2)
        with page_at(url, 1500, 950) as page:
            page.get_by_text("clipped upper").first.wait_for()
            dismiss_notifications(page)
            settle(page)
            page.screenshot(path=str(args.out / "control_room.png"))
            # The what-if lab: epoch 0 re-run as PPG-NCLIP, never stopping early, beside its record.
            page.get_by_text("what-if lab", exact=True).first.click(force=True)
            page.get_by_text("record reproduced").first.wait_for()
            page.locator("xpath=//*[text()='algorithm']/following::input[1]").first.click()
            page.get_by_role("option", name="ppg-nclip", exact=True).click()
            # viser breaks a label's words with <wbr>: the innermost element holding the whole text.
            label = "never stop early"
            checkbox = f"xpath=//*[contains(., '{label}') and not(*[contains(., '{label}')])]/following::input[1]"
            page.locator(checkbox).filter(visible=True).first.check()  # the lab's, not the live run tab's
            page.get_by_role("button", name="re-run the epoch").click()
            page.get_by_text("ppg-nclip: all").first.wait_for()
            page.set_viewport_size({"width": 1500, "height": 2400})
            settle(page)
            box = page.get_by_text("ppg-viz control room").first.bounding_box()
            left = int(box["x"]) - 44 if box else 1080  # the panel's edge, left of its title
            page.screenshot(
                path=str(args.out / "whatif_lab.png"), clip={"x": left, "y": 0, "width": 1500 - left, "height": 2300}
            )


def lesson(args: Args) -> None:
    with serving("demo", "--port", "18081", url=LESSON_URL) as (url, _), page_at(url, 1500, 950) as page:
        page.get_by_text("1 of 6: The four quadrants").first.wait_for()
        dismiss_notifications(page)
        settle(page)
        page.screenshot(path=str(args.out / "lesson.png"))


def main(args: Args) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    makers = {"live_view": live_view, "control_room": control_room, "lesson": lesson}
    for picture in args.only:
        started = time.monotonic()
        makers[picture](args)
        print(f"{picture}: {time.monotonic() - started:.0f} s")


if __name__ == "__main__":
    main(tyro.cli(Args))
