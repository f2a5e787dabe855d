"""The commands as a user runs them from a plain, non-editable install of a built wheel.

The wheel is installed without its dependencies into a fresh venv whose only view of the
development venv is its site-packages directory as a plain path (torch, rerun, viser ...): a
``.pth`` line in a venv that is not a site directory adds the path but does not run the
development venv's own ``.pth`` files, so the editable finder for this checkout is never
installed and ``app``/``ppg_core`` come from the wheel alone. Every command runs from a
folder outside the checkout, so nothing is found in it by accident (the lessons' texts and
the demo batch must come from the wheel: package data and ``share/ppg-viz/assets``).
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import port_flags

ROOT = Path(__file__).resolve().parent.parent
CRASH = "terminate called"
NOT_SOURCES = (".git", ".venv", "build", "runs", "test-artifacts", "*.egg-info", "__pycache__", ".*_cache")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """``(the venv's bin folder, a folder outside the checkout to run in)``."""
    folder = tmp_path_factory.mktemp("install")
    wheels = folder / "wheels"
    # Built from a copy: setuptools reuses a checkout's build/ folder, whose stale modules would ship.
    source = folder / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("ppg_viz-*.whl")
    venv = folder / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (purelib,) = venv.glob("lib/python*/site-packages")
    (purelib / "development_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet", "--no-deps",
         "--no-index", str(wheel)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    work = folder / "work"
    work.mkdir()
    return venv / "bin", work


def ppg_viz(installed: tuple[Path, Path], *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    bin_dir, work = installed
    environment = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    # The rerun executable comes with the rerun-sdk dependency, here the development venv's.
    environment["PATH"] = os.pathsep.join([str(bin_dir), str(Path(sys.executable).parent), os.environ["PATH"]])
    return subprocess.run(
        [str(bin_dir / "ppg-viz"), *args], capture_output=True, text=True, timeout=timeout, cwd=work, env=environment
    )


def test_the_installed_package_is_the_wheel_not_the_checkout(installed: tuple[Path, Path]) -> None:
    bin_dir, work = installed
    where = subprocess.run(
        [str(bin_dir / "python"), "-c", "import app, ppg_core; print(app.__file__); print(ppg_core.__file__)"],
        capture_output=True, text=True, timeout=120, cwd=work,
    )  # fmt: skip
    assert where.returncode == 0, where.stderr
    for line in where.stdout.split():
        assert Path(line).is_relative_to(bin_dir.parent) and not Path(line).is_relative_to(ROOT), line


def test_every_command_runs_and_exits_cleanly_from_the_install(installed: tuple[Path, Path]) -> None:
    listing = ppg_viz(installed, "demo", "--list")
    assert listing.returncode == 0 and listing.stdout.startswith("quadrants: "), listing.stderr
    demo = ppg_viz(installed, "demo", "--no-open", "--serve-secs", "3", *port_flags("--port"))
    assert demo.returncode == 0 and CRASH not in demo.stderr, demo.stderr
    assert "lessons: http://127.0.0.1:" in demo.stdout
    run = installed[1] / "run"
    train = ppg_viz(installed, "train", "--env", "InvertedPendulumBulletEnv-v0", "--epochs", "1", "--steps-per-epoch",
                    "400", "--num-envs", "2", "--max-iterations", "3", "--no-viewer", "--no-control-room", "--no-robot",
                    "--out", str(run))  # fmt: skip
    assert train.returncode == 0 and CRASH not in train.stderr, train.stderr
    assert (run / "run.rrd").is_file() and (run / "progress.csv").is_file()
    replay = ppg_viz(installed, "replay", str(run / "run.rrd"), "--no-open", "--serve-secs", "1",
                     *port_flags("--port", "--web-port"))  # fmt: skip
    assert replay.returncode == 0 and CRASH not in replay.stderr, replay.stderr
    opened = ppg_viz(installed, "open", str(run), "--no-open", "--serve-secs", "2", *port_flags("--port"))
    assert opened.returncode == 0 and CRASH not in opened.stderr, opened.stderr
    bad = ppg_viz(installed, "replay", str(run / "missing.rrd"), "--no-open")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such file" in bad.stderr
