from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

from ppg_core.records import BaseObserver, EpochRecord, EventRecord, IterationRecord, RunInfo
from ppg_viz.serving import stop_process_group


@dataclass
class Recorder(BaseObserver):
    """Keeps every record it is given."""

    infos: list[RunInfo] = field(default_factory=list)
    iterations: list[IterationRecord] = field(default_factory=list)
    epochs: list[EpochRecord] = field(default_factory=list)
    events: list[EventRecord] = field(default_factory=list)
    ended: int = 0

    def on_run_start(self, info: RunInfo) -> None:
        self.infos.append(info)

    def on_iteration(self, record: IterationRecord) -> None:
        self.iterations.append(record)

    def on_epoch(self, record: EpochRecord) -> None:
        self.epochs.append(record)

    def on_event(self, record: EventRecord) -> None:
        self.events.append(record)

    def on_run_end(self) -> None:
        self.ended += 1


class BrokenAfter(gym.Env):
    """A tiny real env that turns an observation (or the reward) non-finite after some steps."""

    def __init__(self, after: int = 150, what: str = "observation") -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.after, self.what, self.steps = after, what, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.standard_normal(3).astype(np.float32), {}

    def step(self, action):
        self.steps += 1
        observation = self.np_random.standard_normal(3).astype(np.float32)
        reward = float(-np.square(action).sum())
        if self.steps > self.after:
            if self.what == "observation":
                observation[0] = np.nan
            else:
                reward = float("inf")
        return observation, reward, False, False, {}


class Unseeded(BrokenAfter):
    """A tiny real env whose steps draw from the operating system's entropy, not its seed:
    replaying its actions cannot bring it back, so it resumes inexactly."""

    def step(self, action):
        observation, reward, terminated, truncated, info = super().step(action)
        return (
            observation + np.random.default_rng().standard_normal(3).astype(np.float32),
            reward,
            terminated,
            truncated,
            info,
        )


gym.register("TestUnseeded-v0", entry_point=Unseeded, kwargs={"after": 10**9})
gym.register("TestBrokenObservation-v0", entry_point=BrokenAfter, kwargs={"what": "observation"})
gym.register("TestBrokenReward-v0", entry_point=BrokenAfter, kwargs={"what": "reward"})


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


def free_ports(count: int = 1) -> list[int]:
    """``count`` different ports nothing listens on at 127.0.0.1 now, picked by the OS (bind to
    port 0): a test never takes a fixed port another program or test may hold. All are bound at
    once, so no two are the same."""
    with contextlib.ExitStack() as stack:
        probes = [stack.enter_context(socket.socket()) for _ in range(count)]
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]


def free_port() -> int:
    """One port nothing listens on at 127.0.0.1 now (see :func:`free_ports`)."""
    return free_ports(1)[0]


def port_flags(*flags: str) -> list[str]:
    """Each flag followed by a port free now: ``port_flags("--port", "--web-port")`` gives
    ``["--port", "41233", "--web-port", "40117"]``."""
    return [item for flag, port in zip(flags, free_ports(len(flags)), strict=True) for item in (flag, str(port))]


def save_what_the_server_holds(grpc_url: str, save_to: Path) -> subprocess.Popen[bytes]:
    """A real client of a rerun server, ``rerun --save FILE URL``, that writes to ``save_to``
    what the server sends a newly connected viewer, as it arrives; kill its process group when
    done. rerun opens a gRPC server of its own too, on 0.0.0.0:9876 unless told otherwise, and
    saves nothing when that port is taken (a CI machine's other rerun, seen): so it gets a free
    port on 127.0.0.1."""
    from ppg_viz.rerun.viewer import rerun_executable

    return subprocess.Popen(
        [rerun_executable(), "--save", str(save_to), *port_flags("--port"), "--bind", "127.0.0.1", grpc_url],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def child_pids(pid: int) -> list[int]:
    """The processes ``pid`` started, from every one of its threads (Linux:
    /proc/<pid>/task/*/children; a thread's fork is listed under it). A thread that ends
    between the listing and the read is skipped (seen in CI: a trainer's threads come and go)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(child) for child in (task / "children").read_text().split()]
        except FileNotFoundError:
            continue
    return found


# ---- the console script ------------------------------------------------------------------------

PPG_VIZ = str(Path(sys.executable).parent / "ppg-viz")
"""The installed ``ppg-viz`` of this interpreter's environment."""


# ---- pages in Chromium ------------------------------------------------------------------------

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
"""Screenshots the browser tests keep, for a person to look at."""
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    # Compile rerun's wasm viewer function by function as it runs: its page shows in about half
    # the time (12 s against 20 s idle here; minutes on a loaded 2-core machine otherwise).
    "--js-flags=--wasm-lazy-compilation",
]
PAGE_TIMEOUT_MS = 90_000
"""Playwright's wait for a click or a screenshot: a software-rendered page on a busy 2-core
machine (the other test worker training beside it) takes longer than its default 30 s."""
VIEWER_URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?url=\S+)")
"""The address of rerun's web viewer page, as ppg-viz prints it."""

needs_chromium = pytest.mark.skipif(
    shutil.which("chromium") is None and not os.environ.get("CI"),
    reason="Debian's chromium is not installed (make test installs it)",
)
"""Mark of a test that drives Chromium. Mark it ``xdist_group("browser")`` too: two
software-rendered Chromiums on 2 cores starve each other past Playwright's timeouts."""


def start_ppg_viz(*args: str, url: re.Pattern[str] = VIEWER_URL) -> tuple[subprocess.Popen[str], str]:
    """``ppg-viz ARGS`` in a process group of its own, and the first address it prints that ``url``
    matches (rerun's viewer page by default); stop it with :func:`stop_group`. What it prints
    after is read and dropped, so that a long run never blocks on a full pipe."""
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
            raise AssertionError(f"ppg-viz exited with {process.returncode} before printing an address")
        match = url.search(line)
        if match:
            threading.Thread(target=process.stdout.read, daemon=True).start()
            return process, match.group(1)
    stop_group(process)
    raise AssertionError("no address printed")


def stop_group(process: subprocess.Popen[str]) -> None:
    """SIGTERM to the process's group (its rerun server too), SIGKILL if it is not gone in 30 s."""
    stop_process_group(process)


@contextlib.contextmanager
def chromium_page(url: str, *, width: int = 1600, height: int = 900) -> Iterator[Any]:
    """A page of Debian's Chromium (headless, drawn in software) open at ``url``, once its canvas
    is there: rerun's web viewer, or a viser page. ``page.context.browser.new_page()`` opens
    another in the same browser; the browser closes when the block ends."""
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(PAGE_TIMEOUT_MS)
            page.goto(url)
            page.wait_for_selector("canvas", timeout=180_000)
            yield page
        finally:
            browser.close()


def screenshot(page: Any, name: str | None = None) -> np.ndarray:
    """``[height, width, 3]`` uint8 of what the page shows now (kept as ``test-artifacts/NAME.png``)."""
    png = page.screenshot(path=str(ARTIFACTS / f"{name}.png") if name else None)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def wait_until_drawn(page: Any, drawn: Callable[[np.ndarray], bool], *, timeout_secs: float = 60.0) -> np.ndarray:
    """Screenshots every 2 s until ``drawn(image)`` or the time is up; the last one. The wasm
    viewer takes 20-30 s on 2 cores to start and draw, and more while it loads a file."""
    deadline = time.monotonic() + timeout_secs
    while True:
        page.wait_for_timeout(2_000)
        image = screenshot(page)
        if drawn(image) or time.monotonic() > deadline:
            return image


def colour_mask(image: np.ndarray, colour: tuple[int, ...], tolerance: int = 12) -> np.ndarray:
    """Mask of the pixels drawn in ``colour`` (RGB, within ``tolerance`` per channel)."""
    return np.abs(image.astype(np.int16) - np.array(colour[:3], np.int16)).max(axis=-1) <= tolerance


def class_pixels(image: np.ndarray, class_id: int, tolerance: int = 12) -> np.ndarray:
    """Mask of the pixels drawn in one plane class's colour."""
    from ppg_viz.palette import CLASS_COLOURS

    return colour_mask(image, CLASS_COLOURS[class_id], tolerance)


def class_coloured_pixels(image: np.ndarray) -> int:
    """Pixels drawn in one of the plane's quadrant colours (within a small tolerance)."""
    from ppg_core.plane import PointClass

    quadrants = (PointClass.Q1, PointClass.Q2, PointClass.Q3, PointClass.Q4)
    return sum(int(class_pixels(image, class_id).sum()) for class_id in quadrants)


def assert_shows_the_plane(image: np.ndarray) -> None:
    colours = len(np.unique(image.reshape(-1, 3), axis=0))
    assert colours > 50, f"blank-looking canvas: {colours} colours"
    assert class_coloured_pixels(image) >= 200, "the plane's points are not drawn"


def screenshot_of_viewer(
    url: str,
    name: str,
    *,
    wait_secs: float = 45.0,
    min_class_pixels: int = 200,
    then: Callable[[Any, np.ndarray], None] | None = None,
) -> np.ndarray:
    """Open a rerun viewer page, wait until the plane's points are drawn (or time runs out), keep a
    screenshot; ``then(page, image)`` acts on the loaded page before it closes."""
    with chromium_page(url) as page:
        image = wait_until_drawn(
            page, lambda image: class_coloured_pixels(image) >= min_class_pixels, timeout_secs=wait_secs
        )
        page.wait_for_timeout(2_000)
        screenshot(page, name)
        if then is not None:
            then(page, image)
    return image


WHOLE_RUN = ["--epochs", "26", "--steps-per-epoch", "100", "--num-envs", "1", "--num-workers", "1", "--target-kl", "None"]  # fmt: skip
"""``ppg-viz train`` flags of a run of 2,106 snapshots in about 10 s (81 an epoch: no early stop),
past the 2,000 timeline units beyond which rerun's own time axis shows only about 1,000 around
the cursor: a view that opens on the whole run draws its first snapshot and its last."""


def curve_reach(image: np.ndarray, box: tuple[slice, slice], colour: tuple[int, ...]) -> tuple[float, float]:
    """Where a curve of ``colour`` starts and ends across the panel ``box`` (rows, columns) of a
    screenshot: the first and last columns it is drawn in, as fractions of the panel's width
    (0 its left edge, 1 its right); (1, 0) when it is not drawn there."""
    columns = np.nonzero(colour_mask(image[box], colour, tolerance=30).any(axis=0))[0]
    width = image[box].shape[1]
    if columns.size == 0:
        return 1.0, 0.0
    return float(columns[0]) / width, float(columns[-1] + 1) / width


VIEWER_TOP_PX, VIEWER_BOTTOM_PX = 36, 29
"""rerun's web viewer around the views, blueprint and selection panels collapsed: its top bar,
and the collapsed time panel at the bottom."""
TITLE_PX = 24
"""A view's title bar (or tab bar)."""


def run_panel(image: np.ndarray, name: str) -> tuple[slice, slice]:
    """(rows, columns) of one view of a run's layout (:mod:`ppg_viz.rerun.blueprint`) in a
    screenshot of the whole page, below its title: ``plane``, a row of ``SIDE_ROWS``
    (``objective``, ``kl``, ``counts``) or a panel of ``SMALL_PANELS`` (``entropy``, ``return``, ``robot``)."""
    from ppg_viz.rerun.blueprint import PLANE_SHARE, SIDE_ROWS, SIDE_SHARE, SMALL_PANELS

    height, width = image.shape[:2]
    top, bottom = VIEWER_TOP_PX, height - VIEWER_BOTTOM_PX
    split = round(width * PLANE_SHARE / (PLANE_SHARE + SIDE_SHARE))
    if name == "plane":
        return slice(top + TITLE_PX, bottom), slice(0, split)

    def spans(shares: dict[str, float], start: int, end: int) -> dict[str, tuple[int, int]]:
        edges = np.cumsum([0.0, *shares.values()]) / sum(shares.values()) * (end - start) + start
        return {key: (round(edges[i]), round(edges[i + 1])) for i, key in enumerate(shares)}

    rows = spans(SIDE_ROWS, top, bottom)
    if name in SMALL_PANELS:
        (row_top, row_bottom), (left, right) = rows["small"], spans(SMALL_PANELS, split, width)[name]
    else:
        (row_top, row_bottom), (left, right) = rows[name], (split, width)
    # A few pixels in from each edge: the separators between views.
    return slice(row_top + TITLE_PX, row_bottom - 3), slice(left + 3, right - 3)


def grid_curve_panel(image: np.ndarray, metric: int) -> tuple[slice, slice]:
    """(rows, columns) of one curve view of a one-env grid's layout
    (:func:`ppg_viz.experiments.grid_recording.grid_blueprint`: its metrics one above the other
    in the left 3/5), below its title; ``metric`` counts from the top (0: the return)."""
    from ppg_viz.experiments.grid_recording import METRICS

    height, width = image.shape[:2]
    top, bottom = VIEWER_TOP_PX, height - VIEWER_BOTTOM_PX
    edges = np.linspace(top, bottom, len(METRICS) + 1).round().astype(int)
    return slice(edges[metric] + TITLE_PX, edges[metric + 1] - 3), slice(3, width * 3 // 5 - 3)


def curve_spans(
    panel: tuple[slice, slice], colour: tuple[int, ...], *, starts_by: float = 0.08
) -> Callable[[np.ndarray], bool]:
    """Whether the curve of ``colour`` runs to the panel's right edge and starts within its first
    ``starts_by`` (after the y axis's labels): its first point and its last are both on screen.
    The axis starts at the timeline's first moment, which may be before the curve's first point."""

    def spans(image: np.ndarray) -> bool:
        start, end = curve_reach(image, panel, colour)
        return start <= starts_by and end >= 0.97

    return spans


def assert_curve_spans(
    image: np.ndarray, panel: tuple[slice, slice], colour: tuple[int, ...], what: str, *, starts_by: float = 0.08
) -> None:
    """:func:`curve_spans`, or say where the curve starts and ends."""
    start, end = curve_reach(image, panel, colour)
    drawn = curve_spans(panel, colour, starts_by=starts_by)(image)
    assert drawn, f"{what}: drawn from {start:.0%} to {end:.0%} of its panel's width"


def rrd_rows(rrd: Path, entity: str, column: str) -> list[list[Any]]:
    """Each logged row of ``entity``'s ``column`` (``Points2D:labels``, ``Points2D:class_ids``) in
    the file, in order: the values of that row (an empty list for a row without them)."""
    from rerun.chunk import RrdReader

    return [
        row or []
        for chunk in RrdReader(str(rrd)).stream()
        if chunk.entity_path.lstrip("/") == entity and column in chunk.to_record_batch().schema.names
        for row in chunk.to_record_batch().column(column).to_pylist()
    ]
