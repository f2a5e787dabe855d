"""How the benchmarks start Chromium: as a user's browser runs on a machine without a GPU.

Shared by ``soak.py``, ``lab_latency.py`` and ``viewer_overhead.py`` (run as ``python bench/X.py``,
so this folder is on the import path). No flag that speeds rerun's viewer up (the tests use
``--js-flags=--wasm-lazy-compilation`` to start it sooner): the figures are what a user waits for.
"""

CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
"""Headless Chromium on a machine without a GPU: software WebGL (never WebGPU: it crashes on SwiftShader)."""
