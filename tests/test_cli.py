"""`ppg-viz train` as a user runs it: bad input, resume after SIGKILL, reproducibility."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import free_ports, port_flags

FAST = [
    "--steps-per-epoch",
    "400",
    "--num-envs",
    "2",
    "--max-iterations",
    "5",
    "--value-iterations",
    "3",
    "--no-viewer",
    "--no-open",
]
ENV = ["--env", "InvertedPendulumBulletEnv-v0"]


def ppg_viz(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``ppg-viz ARGS``; a training run's control room on a free port (its default, 8080, may be
    another program's)."""
    ports = port_flags("--control-port") if args[:1] == ("train",) else []
    return subprocess.run(
        [sys.executable, "-m", "ppg_viz.cli", *args, *ports], capture_output=True, text=True, timeout=timeout
    )


def assert_bad_input(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("ppg-viz: error: ")
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.mark.parametrize(
    ("flags", "fragments"),
    [
        (["--env", "AntBulletEnv-v1"], ["unknown env id", "AntBulletEnv-v0"]),
        (["--env", "CartPole-v1"], ["Discrete", "Box"]),
        (["--steps-per-epoch", "0"], ["--steps-per-epoch must be positive"]),
        (["--epochs", "-3"], ["--epochs must be positive"]),
        (["--total-steps", "0"], ["--total-steps must be positive"]),
        (["--upper", "0"], ["--upper", "> 0"]),
        (["--lower", "0.1"], ["--lower", "< 0"]),
        (["--clip-ratio", "1.0"], ["--clip-ratio", "must be in (0, 1)"]),
        (["--target-kl", "0"], ["--target-kl", "must be > 0"]),
        (["--epochs", "2", "--total-steps", "100"], ["not both"]),
    ],
)
def test_bad_flags_get_one_line_and_exit_2(tmp_path: Path, flags: list[str], fragments: list[str]) -> None:
    out = tmp_path / "out"
    result = ppg_viz("train", *ENV, *FAST, "--out", str(out), *flags)
    assert_bad_input(result, *fragments)
    assert not out.exists(), "nothing is written for bad input"


def test_bad_flags_are_said_before_torch_rerun_and_viser_load(tmp_path: Path) -> None:
    """A person waits for a typo's message: every check of ``train`` runs before torch, rerun and
    viser load (the message came after 5 s here while they loaded first; now under one)."""
    code = (
        "import sys\n"
        "from ppg_viz.commands import main\n"
        "try:\n"
        f"    main(['train', '--plane-every', '0', '--out', {str(tmp_path / 'out')!r}])\n"
        "except SystemExit as error:\n"
        "    print(error.code, sorted(name for name in ('torch', 'rerun', 'viser', 'ray') if name in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.split("\n")[0] == "2 []", result.stdout + result.stderr
    assert result.stderr.strip() == "ppg-viz: error: --plane-every must be positive, got 0"
    assert not (tmp_path / "out").exists()


def test_existing_out_is_never_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    assert_bad_input(ppg_viz("train", *ENV, *FAST, "--epochs", "1", "--out", str(out)), "not empty", "--resume")
    assert [path.name for path in out.iterdir()] == ["precious.txt"]


def test_resume_checks_env_algo_and_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert ppg_viz("train", *ENV, *FAST, "--epochs", "1", "--out", str(out)).returncode == 0
    before = (out / "progress.csv").read_text()
    assert_bad_input(
        ppg_viz("train", "--resume", str(out), "--env", "HopperBulletEnv-v0"), "--env InvertedPendulumBulletEnv-v0"
    )
    assert_bad_input(ppg_viz("train", "--resume", str(out), "--algo", "ppo"), "--algo ppg")
    assert_bad_input(ppg_viz("train", "--resume", str(tmp_path / "nowhere")), "no such run folder")
    (out / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")
    assert_bad_input(ppg_viz("train", "--resume", str(out), "--epochs", "2"), "corrupt")
    assert (out / "progress.csv").read_text() == before


@pytest.mark.slow  # tests/test_exact_resume.py kills the run in every phase, and from outside, in the default run
def test_sigkill_then_resume_loses_at_most_the_epoch_in_flight(tmp_path: Path) -> None:
    out = tmp_path / "run"
    command = [sys.executable, "-m", "ppg_viz.cli", "train", *ENV, *FAST, "--epochs", "200", "--out", str(out)]
    process = subprocess.Popen(
        [*command, *port_flags("--control-port")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    progress = out / "progress.csv"
    deadline = time.monotonic() + 120
    while not (progress.exists() and len(progress.read_text().splitlines()) >= 4):
        assert time.monotonic() < deadline and process.poll() is None
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    import torch

    state = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    rows_at_kill = len(progress.read_text().splitlines()) - 1
    assert state["epochs_done"] >= rows_at_kill - 1, "at most the epoch in flight is lost"
    result = ppg_viz("train", "--resume", str(out), "--epochs", str(state["epochs_done"] + 2))
    assert result.returncode == 0, result.stderr
    epochs = [int(row.split(",")[0]) for row in progress.read_text().splitlines()[1:]]
    assert epochs == list(range(state["epochs_done"] + 2)), "rows continue without gaps or repeats"
    assert '"kind": "resume"' in (out / "events.jsonl").read_text()


def test_a_run_interrupted_in_its_first_epoch_names_no_kept_epoch(tmp_path: Path) -> None:
    """Ctrl-C (here SIGTERM, its twin) before epoch 0 ended: nothing is kept, and the line says so
    instead of "keeps epoch -1", with no --resume to offer (it would refuse the folder)."""
    stdout = tmp_path / "stdout.txt"
    flags = [*ENV, "--steps-per-epoch", "200000", "--num-envs", "2", "--epochs", "1", "--no-viewer", "--no-robot"]
    with stdout.open("w") as output:
        process = subprocess.Popen(
            [sys.executable, "-m", "ppg_viz.cli", "train", *flags, "--out", str(tmp_path / "run"),
             *port_flags("--control-port")],
            stdout=output, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while "training ppg on" not in stdout.read_text():  # the run has started its first epoch
            assert process.poll() is None and time.monotonic() < deadline, process.communicate()[1]
            time.sleep(0.05)
        os.kill(process.pid, signal.SIGTERM)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, stderr
    assert stderr.strip().splitlines() == [
        "interrupted: no epoch finished, nothing kept (nothing to resume: start it again with a new --out)"
    ], stderr


@pytest.mark.slow  # 1.5 minutes; the default run has tests/test_reproducibility.py (1, 2, 4 workers) and test_exact_resume.py (same seed, separate processes)
def test_same_seed_same_num_envs_gives_identical_progress(tmp_path: Path) -> None:
    # Two worker processes answer in any order; the file must not depend on it. Exact on any CPU:
    # both runs are on this machine, and the same seed makes the same operations in the same order.
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        result = ppg_viz("train", *ENV, *FAST, "--num-workers", "2", "--epochs", "2", "--seed", "7", "--out", str(out))
        assert result.returncode == 0, result.stderr
        runs.append((out / "progress.csv").read_bytes())
    assert runs[0] == runs[1]
    other = tmp_path / "c"
    assert ppg_viz("train", *ENV, *FAST, "--epochs", "2", "--seed", "8", "--out", str(other)).returncode == 0
    assert (other / "progress.csv").read_bytes() != runs[0]


def test_help_documents_every_flag() -> None:
    result = ppg_viz("train", "--help")
    assert result.returncode == 0
    for flag in [
        "--env",
        "--algo",
        "--seed",
        "--epochs",
        "--total-steps",
        "--steps-per-epoch",
        "--num-envs",
        "--upper",
        "--lower",
        "--clip-ratio",
        "--target-kl",
        "--max-iterations",
        "--pi-lr",
        "--vf-lr",
        "--out",
        "--resume",
        "--no-viewer",
        "--no-open",
        "--checkpoint-every",
    ]:
        assert flag in result.stdout, flag
    from ppg_core.algorithms import NAMES

    assert "ppo-nclip" in NAMES
    for name in NAMES:  # --algo's choices are the registry's
        assert name in result.stdout, name


def test_the_rerun_servers_memory_limit_is_checked_and_given_to_the_server(tmp_path: Path) -> None:
    out = tmp_path / "run"
    bad = ppg_viz("train", *ENV, *FAST, "--epochs", "1", "--out", str(out), "--server-memory-limit", "lots")
    assert_bad_input(bad, "--server-memory-limit 'lots'", "4GB", "25%")
    assert not out.exists()
    from ppg_viz.rerun.viewer import RerunWebViewer

    grpc_port, web_port = free_ports(2)
    with RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port, memory_limit="300MB") as viewer:
        command_line = Path(f"/proc/{viewer.process.pid}/cmdline").read_bytes().split(b"\0")
        assert command_line[command_line.index(b"--server-memory-limit") + 1] == b"300MB"
