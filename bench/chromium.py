"""How the benchmarks start Chromium: as a user's browser runs on a machine without a GPU.

Shared by ``soak.py``, ``lab_latency.py``, ``viewer_overhead.py`` and ``page_arrivals.py`` (run as
``python bench/X.py``, so this folder is on the import path). No flag that speeds rerun's viewer up
(the tests use ``--js-flags=--wasm-lazy-compilation`` to start it sooner): the figures are what a
user waits for.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator

CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
"""Headless Chromium on a machine without a GPU: software WebGL (never WebGPU: it crashes on SwiftShader)."""


@contextlib.contextmanager
def page_open(url: str | None) -> Iterator[None]:
    """A headless Chromium with ``url`` open (and drawing) while the block runs; nothing if None."""
    if url is None:
        yield
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_FLAGS)
        try:
            browser.new_page(viewport={"width": 1600, "height": 900}).goto(url)
            yield
        finally:
            browser.close()
