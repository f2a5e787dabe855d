"""The architecture's import rules: ppg_core never imports app, and the viser pages never load
rerun's recorder (each view draws from ppg_viz.plane_geometry instead)."""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import ppg_viz.viser

ROOT = Path(__file__).resolve().parent.parent
RECORDER_MODULES = ("ppg_viz.rerun.recorder", "ppg_viz.rerun.plane", "ppg_viz.rerun.blueprint")


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_ppg_core_never_imports_app() -> None:
    offenders = {
        str(path.relative_to(ROOT)): sorted(name for name in imported_modules(path) if name.split(".")[0] == "app")
        for path in (ROOT / "ppg_core").rglob("*.py")
    }
    assert {path: names for path, names in offenders.items() if names} == {}


def test_the_viser_pages_load_no_rerun_recorder() -> None:
    pages = [f"ppg_viz.viser.{module.name}" for module in pkgutil.iter_modules(ppg_viz.viser.__path__)]
    pages.append("ppg_viz.lessons.page")
    assert "ppg_viz.viser.control_room" in pages and "ppg_viz.viser.open_run" in pages
    script = (
        "import importlib, json, sys\n"
        f"for name in {pages!r}: importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    loaded = set(json.loads(result.stdout.strip().splitlines()[-1]))
    assert set(pages) <= loaded, "the pages themselves were imported"
    assert loaded.isdisjoint(RECORDER_MODULES), sorted(loaded & set(RECORDER_MODULES))
