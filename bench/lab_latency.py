"""What the user waits for, in headless Chromium: a what-if re-run, a drag of u_b, a replay's load.

    python bench/lab_latency.py --run-dir runs/<run> --rrd runs/<1M-step run>/run.rrd

Three measurements, each through the ``ppg-viz`` commands and the page only (no app
internals), in Chromium driven by Playwright:

- ``replay`` (with ``--rrd``): ``ppg-viz replay FILE``, timed until the web viewer holds the
  whole file. The criterion, read from the viewer itself (``window._handle`` of rerun's
  page): first every timeline's range in ``viewer_state()`` reaches the file's maximum
  (the first moment it can be whole), then ``save_recording()``, the viewer's own store
  encoded as an .rrd, holds as many rows per entity as the file (read with
  ``rerun.chunk.RrdReader``). The time printed is the start of the first check that
  passes (an upper bound; the check before it failed). "transfer" is when the page's
  gRPC stream stopped receiving bytes: the rest is the viewer ingesting them.
- ``demo`` (default on): ``ppg-viz demo``, one drag of the u_b slider, timed from the
  release until the last uPlot canvas drew.
- ``lab`` (with ``--run-dir``): ``ppg-viz open RUN_DIR``, the "what-if lab" tab, a press
  on "re-run the epoch", timed from the click until both clouds and the curves drew.

For demo and lab, the page is instrumented before it loads: viser's websocket worker's
messages to the page are time-stamped (those carrying plot data are marked), and every
2D-canvas drawing call is time-stamped per canvas. The split: re-run (the maths, as the
page's own message reports it: "re-ran ... in X s"; for the demo, which reports none,
the bundled batch's re-run timed in this process with :mod:`ppg_core.whatif` and marked
so), server and transfer (the rest of the time until the last plot data reached the page:
the page cannot tell the two apart), and drawing (from there to the last canvas drawn).
"updates" counts the plot-data messages after the action: a drag whose stale values are
still computed and drawn after the release shows more than one.
The last line is the last measurement's ``end to end: X.XX s`` (the lab's when it runs).
``--server-threads 2`` runs the served commands with two torch threads (their default is
one), to compare. See docs/benchmarks.md for the figures.
"""

from __future__ import annotations

import base64
import collections
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro
from chromium import CHROMIUM_FLAGS
from playwright.sync_api import Page, sync_playwright

PAGE_PROBE = """
(() => {
  const marks = { actions: [], messages: [], draws: {} };
  window.__latency = marks;
  let next = 1;
  for (const op of ["fill", "stroke", "fillRect", "strokeRect", "clearRect", "fillText", "drawImage", "putImageData"]) {
    const original = CanvasRenderingContext2D.prototype[op];
    CanvasRenderingContext2D.prototype[op] = function (...args) {
      const canvas = this.canvas;
      if (canvas.__latencyId === undefined) canvas.__latencyId = next++;
      marks.draws[canvas.__latencyId] = performance.now();
      return original.apply(this, args);
    };
  }
  const PageWorker = window.Worker;
  window.Worker = class extends PageWorker {
    constructor(...args) {
      super(...args);
      this.addEventListener("message", (event) => {
        const data = event.data || {};
        let plot = false;
        const texts = [];
        for (const message of data.messages || []) {
          const fields = Object.assign({}, message.props || {}, message.updates || {});
          if ("data" in fields) plot = true;
          for (const value of Object.values(fields)) if (typeof value === "string") texts.push(value);
        }
        marks.messages.push({ t: performance.now(), plot, text: texts.join(" | ") });
      });
    }
  };
  for (const kind of ["click", "pointerup"]) {
    document.addEventListener(kind, () => marks.actions.push({ kind, t: performance.now() }), true);
  }
})();
"""

PAGE_STATE = """
(since) => {
  const marks = window.__latency;
  const plots = new Set();
  for (const plot of document.querySelectorAll(".uplot canvas")) plots.add(plot.__latencyId);
  const draws = Object.entries(marks.draws).filter(([id, t]) => plots.has(Number(id)) && t > since).map(([, t]) => t);
  const messages = marks.messages.filter((m) => m.t > since);
  const data = messages.filter((m) => m.plot).map((m) => m.t);
  return {
    now: performance.now(),
    action: Math.max(since, ...marks.actions.filter((a) => a.t > since).map((a) => a.t)),
    views: data.length,
    last_data: data.length ? Math.max(...data) : null,
    last_message: messages.length ? Math.max(...messages.map((m) => m.t)) : null,
    last_draw: draws.length ? Math.max(...draws) : null,
    text: messages.map((m) => m.text).join(" | "),
  };
}
"""


@dataclass(frozen=True)
class Options:
    run_dir: Path | None = None
    """A run folder with kept epochs (batches/) for the lab; none: no lab measurement."""
    rrd: Path | None = None
    """A run.rrd to replay until the viewer holds it whole; none: no replay measurement."""
    demo: bool = True
    """Time one drag of u_b in ppg-viz demo (--no-demo not to)."""
    repeats: int = 3
    """Clicks (lab) and drags (demo); the median is the figure."""
    quiet_secs: float = 1.5
    """An action is finished when no message and no drawing followed its data for this long."""
    replay_timeout_secs: float = 900.0
    chromium: str = "chromium"
    """The Chromium executable (Debian's; playwright install cannot download here)."""
    ppg_viz: str = "ppg-viz"
    """The command; the venv's is used when it sits beside this Python."""
    server_threads: int | None = None
    """--torch-threads for the served commands (torch's thread count there); None: their default."""


def command_path(options: Options) -> str:
    beside = Path(sys.executable).with_name(options.ppg_viz)
    return str(beside) if beside.exists() else options.ppg_viz


@contextmanager
def serving(command: list[str], options: Options) -> Iterator[str]:
    """Run a ``ppg-viz`` command that serves a page; yield the URL it prints; stop its process group."""
    if options.server_threads is not None:
        command = [*command, "--torch-threads", str(options.server_threads)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)  # fmt: skip
    try:
        assert process.stdout is not None
        for line in process.stdout:
            found = re.search(r"(http://\S+)", line)
            if found:
                yield found.group(1)
                return
        raise RuntimeError(f"{' '.join(command)} exited before printing its URL (code {process.wait()})")
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)


def settle(page: Page, since: float, options: Options, timeout_secs: float = 120.0) -> dict[str, Any]:
    """Wait until plot data came after ``since`` (page ms) and the page has been quiet since."""
    deadline = time.monotonic() + timeout_secs
    while True:
        state = page.evaluate(PAGE_STATE, since)
        last = max(value for value in (state["last_message"], state["last_draw"], since) if value is not None)
        drawn = state["last_data"] is not None and (state["last_draw"] or 0.0) >= state["last_data"]
        answered = drawn or "busy" in state["text"]  # a refused click sends no data
        if answered and state["now"] - last > 1000 * options.quiet_secs:
            return state
        if time.monotonic() > deadline:
            raise TimeoutError(f"no plot data drawn within {timeout_secs:.0f} s of the action")
        page.wait_for_timeout(100)


def report(name: str, states: list[dict[str, Any]], rerun_secs: list[float], rerun_source: str) -> None:
    """Print the split of each repeat and the medians; the last line is the end to end."""
    rows = []
    for state, rerun in zip(states, rerun_secs, strict=True):
        start, last, drawn = (state[key] / 1000 for key in ("action", "last_data", "last_draw"))
        rows.append((rerun, last - start - rerun, drawn - last, drawn - start, state["views"]))
    for number, row in enumerate(rows):
        print(f"{name} {number + 1}: " + ", ".join(f"{value:.2f}" for value in row))
    median = [statistics.median(column) for column in zip(*rows, strict=True)]
    print(f"{name}: re-run {median[0]:.2f} s ({rerun_source}), server and transfer to the page {median[1]:.2f} s, "
          f"drawing {median[2]:.2f} s, updates {median[4]:.0f} (medians of {len(rows)}: re-run, server and "
          "transfer, drawing, end to end, updates)")  # fmt: skip
    print(f"end to end: {median[3]:.2f} s", flush=True)


def reported_rerun_secs(text: str) -> float | None:
    found = re.search(r"re-ran[^|]*? in (\d+(?:\.\d+)?) s", text)
    return float(found.group(1)) if found else None


def in_process_rerun_secs(kept_path: Path, options_threads: int | None, **changes: Any) -> float:
    """The kept epoch's re-run alone, in this process (the page does not report it), with the
    served commands' torch thread count when ``--server-threads`` sets it."""
    import torch

    from ppg_core.whatif import load_kept_epoch, rerun_epoch

    torch.set_num_threads(1 if options_threads is None else options_threads)  # the demo's --torch-threads default
    kept = load_kept_epoch(kept_path)
    rerun_epoch(kept, **changes)  # warm-up: first-call costs are not what a drag waits for
    started = time.perf_counter()
    rerun_epoch(kept, **changes)
    return time.perf_counter() - started


def measure_lab(page: Page, options: Options) -> None:
    assert options.run_dir is not None
    with serving([command_path(options), "open", str(options.run_dir), "--no-open", "--port", "18611"], options) as url:
        page.goto(url)
        page.get_by_text("what-if lab", exact=True).click()
        # The first kept epoch loads by itself; a click before it is done is refused and retried below.
        page.get_by_text("record reproduced in", exact=False).first.wait_for(timeout=120_000)
        settle(page, 0.0, options)
        states, reruns = [], []
        for _ in range(options.repeats + 5):
            since = page.evaluate("performance.now()")
            page.get_by_role("button", name="re-run the epoch").click()
            state = settle(page, since, options)
            rerun = reported_rerun_secs(state["text"])
            # A click counts once the page answers it with its re-run: a refused one ("busy",
            # the page still loading an epoch) or one whose answer was another load's, is retried.
            if rerun is not None:
                states.append(state)
                reruns.append(rerun)
            if len(states) == options.repeats:
                break
    if not states:
        raise RuntimeError("no click was answered with 're-ran ... in X s': has the lab's message changed?")
    report("lab", states, reruns, "as the page reports it")


def measure_demo(page: Page, options: Options) -> None:
    with serving([command_path(options), "demo", "--no-open", "--port", "18621"], options) as url:
        page.goto(url)
        slider = page.locator('[role="slider"][aria-valuemax="1"]').first
        slider.wait_for(timeout=120_000)
        settle(page, 0.0, options)
        states = []
        for repeat in range(options.repeats):
            box = slider.bounding_box()
            assert box is not None
            x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            since = page.evaluate("performance.now()")
            page.mouse.move(x, y)
            page.mouse.down()
            page.mouse.move(x + (40 if repeat % 2 == 0 else -40), y, steps=8)
            page.mouse.up()
            states.append(settle(page, since, options))
    upper = float(slider.get_attribute("aria-valuenow") or 0.2)
    try:
        from ppg_core.whatif import load_kept_epoch  # noqa: F401  (the demo batch is a kept epoch)

        bundled = Path(__file__).resolve().parents[1] / "assets" / "demo_batch_ant.pt"
        rerun = in_process_rerun_secs(bundled, options.server_threads, upper=upper)
    except (ImportError, OSError, ValueError) as error:
        print(f"demo: the re-run could not be timed in this process ({error}); counted as server time")
        rerun = 0.0
    report("demo", states, [rerun] * len(states), "timed in this process, not on the page")


def entity_rows(path: Path) -> tuple[collections.Counter[str], dict[str, int]]:
    """Rows per entity and each timeline's maximum, with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: collections.Counter[str] = collections.Counter()
    maxima: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file still being written has no footer
        for chunk in RrdReader(str(path)).stream():
            batch = chunk.to_record_batch()
            rows[chunk.entity_path] += batch.num_rows
            for name in ("update", "epoch", "iteration", "env_steps", "frame"):
                if name in batch.schema.names:
                    values = [value for value in batch.column(name).to_pylist() if value is not None]
                    if values:
                        maxima[name] = max(maxima.get(name, 0), max(values))
    return rows, maxima


def viewer_timeline_maxima(state: bytes) -> dict[str, int]:
    """Each timeline's largest time in the viewer's GetStateResponse (protobuf, read by hand:
    recording = field 3, its timelines = field 2, each with name 1.1 and range 3 = (min 1, max 2))."""

    def fields(data: bytes) -> list[tuple[int, Any]]:
        out: list[tuple[int, Any]] = []
        at = 0
        while at < len(data):
            value: Any
            key, at = varint(data, at)
            kind = key & 7
            if kind == 0:
                value, at = varint(data, at)
            elif kind == 2:
                length, at = varint(data, at)
                value, at = data[at : at + length], at + length
            else:
                width = 8 if kind == 1 else 4
                value, at = data[at : at + width], at + width
            out.append((key >> 3, value))
        return out

    def varint(data: bytes, at: int) -> tuple[int, int]:
        value = shift = 0
        while True:
            byte = data[at]
            at += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value, at

    maxima = {}
    for recording in (value for number, value in fields(state) if number == 3):
        for timeline in (value for number, value in fields(recording) if number == 2):
            parts = dict(fields(timeline))
            name = dict(fields(parts[1]))[1].decode()
            maxima[name] = dict(fields(parts.get(3, b""))).get(2, 0)
    return maxima


def measure_replay(page: Page, options: Options) -> None:
    assert options.rrd is not None
    rows, maxima = entity_rows(options.rrd)
    print(f"replay: {options.rrd}, {options.rrd.stat().st_size / 1e6:.1f} MB, maxima {maxima}", flush=True)
    received = {"bytes": 0, "last": time.monotonic()}
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    proxy_requests: set[str] = set()
    cdp.on("Network.requestWillBeSent", lambda event: proxy_requests.add(event["requestId"])
           if any(part in event["request"]["url"] for part in ("/proxy", "rerun.", "/ppg-viz/files/")) else None)  # fmt: skip

    def on_data(event: dict[str, Any]) -> None:
        if event["requestId"] in proxy_requests:
            received["bytes"] += event.get("dataLength", 0)
            received["last"] = time.monotonic()

    cdp.on("Network.dataReceived", on_data)
    with serving([command_path(options), "replay", str(options.rrd), "--no-open", "--port", "18631",
                  "--web-port", "18632"], options) as url:  # fmt: skip
        started = time.monotonic()
        page.goto(url)
        page.wait_for_function("window._handle !== undefined", timeout=120_000)
        app_started = time.monotonic() - started
        whole_timelines = None
        while time.monotonic() - started < options.replay_timeout_secs:
            seen = viewer_timeline_maxima(bytes(page.evaluate("Array.from(window._handle.viewer_state())")))
            if all(seen.get(name, -1) >= value for name, value in maxima.items()):
                whole_timelines = time.monotonic() - started
                break
            page.wait_for_timeout(500)
        if whole_timelines is None:
            raise TimeoutError(
                f"the viewer's timelines did not reach the file's within {options.replay_timeout_secs} s"
            )
        while True:
            checked = time.monotonic() - started
            encoded = page.evaluate("""() => { const data = window._handle.save_recording(); let text = "";
                for (let at = 0; at < data.length; at += 32768) text += String.fromCharCode.apply(null, data.subarray(at, at + 32768));
                return btoa(text); }""")  # fmt: skip
            with tempfile.NamedTemporaryFile(suffix=".rrd") as handle:
                handle.write(base64.b64decode(encoded))
                handle.flush()
                held, _ = entity_rows(Path(handle.name))
            short = [entity for entity, count in rows.items() if held[entity] < count and not entity.startswith("/__")]
            if not short:
                break
            if time.monotonic() - started > options.replay_timeout_secs:
                raise TimeoutError(f"after {options.replay_timeout_secs} s the viewer still lacks rows of {short[:3]}")
            page.wait_for_timeout(1000)
    transfer = received["last"] - started
    print(f"replay: page and viewer started {app_started:.1f} s, the stream's {received['bytes'] / 1e6:.1f} MB "
          f"received by {transfer:.1f} s, every timeline whole at {whole_timelines:.1f} s, every row held at {checked:.1f} s")  # fmt: skip
    print(f"end to end: {checked:.2f} s", flush=True)


def main(options: Options) -> None:
    executable = shutil.which(options.chromium)
    if executable is None:
        raise SystemExit(f"{options.chromium} not found: apt-get install chromium")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_FLAGS)
        try:
            for wanted, measure in ((options.rrd, measure_replay), (options.demo, measure_demo),
                                    (options.run_dir, measure_lab)):  # fmt: skip
                if wanted:
                    page = browser.new_page(viewport={"width": 1600, "height": 1000})
                    page.add_init_script(PAGE_PROBE)
                    measure(page, options)
                    page.close()
        finally:
            browser.close()


if __name__ == "__main__":
    main(tyro.cli(Options))
