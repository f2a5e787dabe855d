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
import zipfile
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


def test_the_wheel_adds_no_module_named_app(installed: tuple[Path, Path]) -> None:
    _, work = installed
    (wheel,) = (work.parent / "wheels").glob("ppg_viz-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        top_level = {name.split("/")[0] for name in archive.namelist() if not name.startswith("ppg_viz-")}
    assert top_level == {"ppg_viz", "ppg_core"}, top_level


def install_beside(tmp_path: Path, first: list[str], extra: str, packages: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """A fresh venv gets ``first`` from the package index, then the ppg-viz wheel (with ``extra``)
    and its dependencies: ``packages``' versions before and after."""
    wheels, source = tmp_path / "wheels", tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(source)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (wheel,) = wheels.glob("ppg_viz-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    torch_cpu = ["torch==2.13.0", "--extra-index-url", "https://download.pytorch.org/whl/cpu"]

    def versions() -> list[str]:
        read = f"from importlib.metadata import version as v; print(*(v(name) for name in {packages!r}))"
        return subprocess.run([str(venv / "bin" / "python"), "-c", read], capture_output=True, text=True).stdout.split()

    subprocess.run([*pip, *first, *torch_cpu], check=True, capture_output=True, timeout=1800)
    before = versions()
    subprocess.run([*pip, f"{wheel}{extra}", *torch_cpu], check=True, capture_output=True, timeout=1800)
    return before, versions()


@pytest.mark.slow
def test_installing_beside_stable_baselines3_changes_neither_it_nor_gymnasium(tmp_path: Path) -> None:
    """A fresh venv gets stable-baselines3 2.9.2 from the package index, then the ppg-viz wheel
    with its dependencies: pip changes neither stable-baselines3's version nor gymnasium's.
    (Minutes: it downloads or unpacks torch, Ray and the simulators; run with -m slow.)"""
    before, after = install_beside(tmp_path, ["stable-baselines3==2.9.2"], "", ("stable-baselines3", "gymnasium"))
    assert after == before and before[0] == "2.9.2", (before, after)


@pytest.mark.slow
def test_installing_the_trl_extra_beside_trl_changes_neither_it_nor_transformers_nor_torch(tmp_path: Path) -> None:
    """The same for ``ppg-viz[trl]`` beside trl 1.20.0 and transformers 5.27.1: pip changes none
    of trl's, transformers' or torch's versions."""
    packages = ("trl", "transformers", "torch")
    before, after = install_beside(tmp_path, ["trl==1.20.0", "transformers==5.27.1"], "[trl]", packages)
    assert after == before and before[:2] == ["1.20.0", "5.27.1"], (before, after)


def test_the_wheel_asks_nothing_that_stable_baselines3_s_environment_lacks(installed: tuple[Path, Path]) -> None:
    """The quick form of the test above: every requirement of the wheel that stable-baselines3
    shares (gymnasium, numpy, torch) accepts the versions installed beside stable-baselines3 2.9.2
    here, so pip has nothing to change; and stable-baselines3's own requirements hold."""
    from importlib.metadata import distribution, version

    from packaging.requirements import Requirement

    (wheel,) = (installed[1].parent / "wheels").glob("ppg_viz-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        (metadata,) = [name for name in archive.namelist() if name.endswith(".dist-info/METADATA")]
        lines = archive.read(metadata).decode().splitlines()
    ours = [Requirement(line.split(":", 1)[1].strip()) for line in lines if line.startswith("Requires-Dist:")]
    theirs = [Requirement(text) for text in distribution("stable-baselines3").requires or []]
    shared = {requirement.name for requirement in theirs if requirement.marker is None}
    assert version("stable-baselines3") == "2.9.2" and {"gymnasium", "numpy", "torch"} <= shared
    for requirement in [*ours, *theirs]:
        if requirement.marker is None and requirement.name in shared:
            assert requirement.specifier.contains(version(requirement.name), prereleases=True), requirement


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
        [str(bin_dir / "python"), "-c", "import ppg_viz, ppg_core; print(ppg_viz.__file__); print(ppg_core.__file__)"],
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


def test_the_trl_extra_changes_nothing_installed_beside_trl() -> None:
    """``pip install 'ppg-viz[trl]'`` beside trl 1.20.0 and its transformers: every requirement
    ppg-viz and its ``trl`` extra share with trl's environment (torch, transformers, numpy, ...)
    accepts the versions installed here, so pip has nothing to change; trl's own hold too."""
    import tomllib
    from importlib.metadata import PackageNotFoundError, distribution, version

    from packaging.requirements import Requirement

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    ours = [Requirement(text) for text in [*project["dependencies"], *project["optional-dependencies"]["trl"]]]
    assert [str(requirement) for requirement in ours if requirement.name == "trl"] == ["trl==1.20.0"]
    assert not [requirement for requirement in ours if requirement.name in ("transformers", "torch") and "==" in str(requirement)]
    theirs = [Requirement(text) for text in distribution("trl").requires or []]
    for requirement in [*ours, *theirs]:
        if requirement.marker is not None:
            continue
        try:
            installed = version(requirement.name)
        except PackageNotFoundError:
            continue  # an optional part trl does not need here
        assert requirement.specifier.contains(installed, prereleases=True), (requirement, installed)
