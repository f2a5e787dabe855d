"""Disk trouble is a clear error: a full or read-only run folder never leaves a half-written file.

Real file systems, no mocks: a small tmpfs mounted for the test (so a full disk never means
the real disk), filled up, remounted read-only, or with a folder made immutable
(``chattr +i``, which binds root too, unlike ``chmod``). Mounting needs root (or
CAP_SYS_ADMIN); elsewhere these tests skip and say so.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import io
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from ppg_core.config import TrainConfig
from ppg_core.records import BaseObserver, EpochRecord, EventRecord
from ppg_core.run_files import PROGRESS_COLUMNS, TIMING_COLUMNS, RunFiles, RunFolderError
from ppg_core.trainer import Trainer

ENV = "InvertedPendulumBulletEnv-v0"


def mount_tmpfs(folder: Path, size_kib: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root; the disk tests run as root (CI's container does)")
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(folder)], capture_output=True, text=True
    )
    if result.returncode != 0:
        pytest.skip(f"this sandbox does not permit mounting a tmpfs ({result.stderr.strip()})")


@contextlib.contextmanager
def small_disk(folder: Path, size_kib: int) -> Iterator[Path]:
    mount_tmpfs(folder, size_kib)
    try:
        yield folder
    finally:
        # Immutable files would survive in nothing once unmounted, but say so for the next reader.
        subprocess.run(["chattr", "-R", "-i", str(folder)], capture_output=True)
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 2 MiB tmpfs."""
    with small_disk(tmp_path / "disk", 2048) as folder:
        yield folder


def fill(disk: Path) -> None:
    """Leave no free page on ``disk``."""
    with open(disk / "filler", "ab", buffering=0) as handle:
        chunk = b"\0" * 65536
        with contextlib.suppress(OSError):
            while True:
                handle.write(chunk)
        with contextlib.suppress(OSError):
            while True:
                handle.write(b"\0")


def remount(disk: Path, mode: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{mode}", str(disk)], check=True, capture_output=True)


def config() -> TrainConfig:
    return TrainConfig(
        env=ENV,
        epochs=3,
        steps_per_epoch=400,
        num_envs=2,
        num_workers=1,
        max_iterations=5,
        value_iterations=3,
        robot_every=0,
    )


def record(epoch: int) -> EpochRecord:
    returns = np.array([10.0 + epoch, 12.5])
    return EpochRecord(
        epoch=epoch,
        env_steps=400 * (epoch + 1),
        last_update=epoch,
        episode_returns=returns,
        episode_lengths=np.array([10.0, 12.0]),
        stop_iteration=5,
        early_stopped=False,
        value_loss_before=1.0 / 3.0,
        value_loss_after=0.25,
        value_steps=3,
        explained_variance=0.1,
        policy_std=1.0,
        entropy=0.9189385332046727,
        kl_k1=1e-3,
        kl_exact=1.1e-3,
        clipped_fraction=0.0,
        objective_before=0.0,
        objective_after=0.012345678901234,
        steps_per_second=1234.5,
        epoch_secs=0.324,
        wall_secs=0.324 * (epoch + 1),
        rollout_secs=0.2,
        update_secs=0.1,
        policy_secs=0.1,
        value_secs=0.02,
        policy_state={},
    )


def checkpoint(epochs_done: int) -> dict[str, object]:
    return {"epochs_done": epochs_done, "weights": torch.full((60_000,), float(epochs_done))}


def assert_one_line(error: RunFolderError, *fragments: str) -> None:
    message = str(error)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def assert_whole_rows(path: Path, columns: tuple[str, ...]) -> list[list[str]]:
    data = path.read_bytes()
    assert data.endswith(b"\r\n"), data[-80:]
    rows = list(csv.reader(io.StringIO(data.decode())))
    assert rows[0] == list(columns)
    assert all(len(row) == len(columns) for row in rows), rows
    assert [int(row[0]) for row in rows[1:]] == list(range(len(rows) - 1))
    return rows


def loads(path: Path) -> dict[str, object]:
    state = torch.load(path, weights_only=True)
    assert isinstance(state, dict)
    return state


# ---- the run folder's functions, on a full, read-only or immutable file system ------------------


def test_a_full_disk_keeps_the_last_checkpoint_whole(disk: Path) -> None:
    files = RunFiles.create(disk / "run", config(), {})
    files.save_checkpoint(checkpoint(1), epoch=1, keep_numbered=True)
    before = (files.checkpoint_dir / "last.pt").read_bytes()
    fill(disk)
    with pytest.raises(RunFolderError) as caught:
        files.save_checkpoint(checkpoint(2), epoch=2, keep_numbered=True)
    assert caught.value.errno_code == errno.ENOSPC
    assert_one_line(
        caught.value,
        f"run folder {disk / 'run'}: no space left on device while writing checkpoints/last.pt",
        "nothing is half-written",
        "checkpoints/last.pt keeps epoch 0",
        f"free some space, then continue with: ppg-viz train --resume {disk / 'run'}",
    )
    assert (files.checkpoint_dir / "last.pt").read_bytes() == before
    assert loads(files.checkpoint_dir / "last.pt")["epochs_done"] == 1
    assert sorted(path.name for path in files.checkpoint_dir.iterdir()) == ["epoch_00001.pt", "last.pt"]
    with pytest.raises(RunFolderError, match=r"while writing batches/epoch_00002\.pt"):
        files.save_batch(2, {"observations": torch.zeros(60_000)})
    assert not any(files.batch_path(2).parent.glob("*.tmp"))
    (disk / "filler").unlink()
    files.save_checkpoint(checkpoint(2), epoch=2, keep_numbered=False)
    assert loads(files.checkpoint_dir / "last.pt")["epochs_done"] == 2


def test_a_full_disk_cuts_a_partial_row_back_off(disk: Path) -> None:
    """A row that crosses into a page the disk does not have is written in part, then cut off."""
    files = RunFiles.create(disk / "run", config(), {})
    files.append_event(EventRecord(0, 0, 0, "control", "before the disk filled"))
    fill(disk)
    written = 0
    with pytest.raises(RunFolderError) as caught:
        for epoch in range(100):  # a page holds about 13 rows of progress.csv
            files.append_epoch(record(epoch))
            written += 1
    assert 0 < written < 100
    assert_one_line(caught.value, "no space left on device while writing progress.csv", "no checkpoint yet")
    assert len(assert_whole_rows(disk / "run" / "progress.csv", PROGRESS_COLUMNS)) == written + 1
    assert len(assert_whole_rows(disk / "run" / "timing.csv", TIMING_COLUMNS)) == written + 1
    # An event longer than a page: the part that fits is written, then cut back off.
    events = (disk / "run" / "events.jsonl").read_bytes()
    with pytest.raises(RunFolderError, match=r"while writing events\.jsonl"):
        files.append_event(EventRecord(0, 0, 0, "control", "x" * 20_000))
    assert (disk / "run" / "events.jsonl").read_bytes() == events


def test_progress_and_timing_rows_go_in_together(disk: Path) -> None:
    files = RunFiles.create(disk / "run", config(), {})
    files.append_epoch(record(0))
    progress = (disk / "run" / "progress.csv").read_bytes()
    subprocess.run(["chattr", "+i", str(disk / "run" / "timing.csv")], check=True)
    with pytest.raises(RunFolderError) as caught:
        files.append_epoch(record(1))
    assert caught.value.errno_code == errno.EPERM
    assert_one_line(caught.value, "operation not permitted while writing timing.csv", "make the folder writable")
    assert (disk / "run" / "progress.csv").read_bytes() == progress


def test_an_epoch_whose_checkpoint_fails_leaves_no_rows(disk: Path) -> None:
    """The trainer appends an epoch's rows, then saves its checkpoint: both stand or neither."""
    files = RunFiles.create(disk / "run", config(), {})
    files.append_epoch(record(0))
    files.save_checkpoint(checkpoint(1), epoch=1, keep_numbered=False)
    progress, timing = (disk / "run" / "progress.csv").read_bytes(), (disk / "run" / "timing.csv").read_bytes()
    files.append_epoch(record(1))
    subprocess.run(["chattr", "+i", str(files.checkpoint_dir)], check=True)
    with pytest.raises(RunFolderError, match="keeps epoch 0"):
        files.save_checkpoint(checkpoint(2), epoch=2, keep_numbered=False)
    assert (disk / "run" / "progress.csv").read_bytes() == progress
    assert (disk / "run" / "timing.csv").read_bytes() == timing


def test_a_read_only_file_system_is_one_line(disk: Path) -> None:
    files = RunFiles.create(disk / "run", config(), {})
    files.save_checkpoint(checkpoint(3), epoch=3, keep_numbered=False)
    remount(disk, "ro")
    try:
        for write, name in [
            (lambda: files.append_epoch(record(3)), "progress.csv"),
            (lambda: files.append_event(EventRecord(0, 3, 0, "control", "x")), "events.jsonl"),
            (lambda: files.save_checkpoint(checkpoint(4), epoch=4, keep_numbered=False), "checkpoints/last.pt"),
            (lambda: files.save_batch(3, {}), "batches"),
        ]:
            with pytest.raises(RunFolderError) as caught:
                write()
            assert caught.value.errno_code == errno.EROFS
            assert_one_line(
                caught.value,
                f"read-only file system while writing {name}",
                "checkpoints/last.pt keeps epoch 2",
                "make the file system writable",
            )
        with pytest.raises(
            RunFolderError,
            match=r"new: read-only file system while writing the folder itself; nothing is half-written, no checkpoint yet",
        ):
            RunFiles.create(disk / "new", config(), {})
    finally:
        remount(disk, "rw")
    assert loads(files.checkpoint_dir / "last.pt")["epochs_done"] == 3


def test_resume_drops_a_partial_last_row(disk: Path) -> None:
    """A crash of the machine (not of the process) can still leave a partial row; resume cuts it."""
    files = RunFiles.create(disk / "run", config(), {})
    for epoch in range(3):
        files.append_epoch(record(epoch))
        files.append_event(EventRecord(0, epoch, 0, "control", f"epoch {epoch}"))
    for name in ("progress.csv", "timing.csv", "events.jsonl"):
        with open(disk / "run" / name, "ab") as handle:
            handle.write(b"3,1.5")
    RunFiles(disk / "run").truncate_to(2)
    assert len(assert_whole_rows(disk / "run" / "progress.csv", PROGRESS_COLUMNS)) == 3
    assert len(assert_whole_rows(disk / "run" / "timing.csv", TIMING_COLUMNS)) == 3
    lines = (disk / "run" / "events.jsonl").read_text().splitlines()
    # Epoch 2's control event goes with its row: last.pt, from before epoch 2, does not hold that change.
    assert [json.loads(line)["message"] for line in lines] == ["epoch 0", "epoch 1"]


def test_resume_keeps_the_rows_of_a_timing_csv_from_before_its_phase_columns(tmp_path: Path) -> None:
    files = RunFiles.create(tmp_path / "run", config(), {})
    older = "Epoch,Time,EpochSecs,StepsPerSecond\n0,0.3,0.3,1300.0\n1,0.6,0.3,1290.0\n"
    (tmp_path / "run" / "timing.csv").write_text(older)
    files.truncate_to(2)
    files.append_epoch(record(2))
    rows = (tmp_path / "run" / "timing.csv").read_text().splitlines()
    assert rows[0] == ",".join(TIMING_COLUMNS)
    assert rows[1:3] == ["0,0.3,0.3,1300.0", "1,0.6,0.3,1290.0"] and rows[3].startswith("2,")


# ---- a real tiny training ----------------------------------------------------------------------


class ReadOnlyAfter(BaseObserver):
    """Remounts the run's file system read-only after the first epoch, as a failing disk would."""

    def __init__(self, disk: Path) -> None:
        self.disk = disk

    def on_epoch(self, record: EpochRecord) -> None:
        if record.epoch == 0:
            remount(self.disk, "ro")


def test_training_on_a_folder_gone_read_only_stops_with_a_whole_checkpoint(disk: Path) -> None:
    run_dir = disk / "run"
    trainer = Trainer(config(), run_dir=run_dir, observers=[ReadOnlyAfter(disk)])
    try:
        try:
            result = trainer.run()
        except RunFolderError as error:  # before the trainer turns it into a stop
            message = str(error)
        else:
            assert result.status != "finished"
            message = result.reason
    finally:
        remount(disk, "rw")
    assert "\n" not in message
    assert f"run folder {run_dir}: read-only file system while writing" in message
    assert (
        f"checkpoints/last.pt keeps epoch 0; make the file system writable, then continue with: ppg-viz train --resume {run_dir}"
        in message
    )
    assert loads(run_dir / "checkpoints" / "last.pt")["epochs_done"] == 1
    assert len(assert_whole_rows(run_dir / "progress.csv", PROGRESS_COLUMNS)) == 2  # as last.pt: epoch 0
    assert not list(run_dir.rglob("*.tmp"))
    resumed = Trainer(config(), run_dir=run_dir, observers=[], resume=True).run()
    assert resumed.status == "finished" and resumed.epochs_done == 3
    assert len(assert_whole_rows(run_dir / "progress.csv", PROGRESS_COLUMNS)) == 4


def ppg_viz(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ppg_viz.cli", *args], capture_output=True, text=True, timeout=300)


def test_ppg_viz_train_on_a_folder_made_immutable_mid_run_says_one_line(disk: Path) -> None:
    run_dir = disk / "run"
    flags = ["--env", ENV, "--steps-per-epoch", "400", "--num-envs", "2", "--max-iterations", "5"]
    flags += ["--value-iterations", "3", "--robot-every", "0", "--no-viewer", "--no-control-room", "--no-open"]

    def lock_checkpoints() -> None:
        last = run_dir / "checkpoints" / "last.pt"
        deadline = time.monotonic() + 120
        while not last.exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        subprocess.run(["chattr", "+i", str(run_dir / "checkpoints")], check=True)

    locker = threading.Thread(target=lock_checkpoints)
    locker.start()
    result = ppg_viz("train", *flags, "--epochs", "8", "--out", str(run_dir))
    locker.join()
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 4 and len(lines) == 1, result.stderr
    assert "operation not permitted while writing checkpoints/" in lines[0]
    assert f"--resume {run_dir}" in lines[0]
    epochs_done = loads(run_dir / "checkpoints" / "last.pt")["epochs_done"]
    assert isinstance(epochs_done, int) and 1 <= epochs_done < 8
    assert len(assert_whole_rows(run_dir / "progress.csv", PROGRESS_COLUMNS)) == epochs_done + 1
    subprocess.run(["chattr", "-i", str(run_dir / "checkpoints")], check=True)
    resumed = ppg_viz("train", *flags, "--epochs", "8", "--resume", str(run_dir))
    assert resumed.returncode == 0, resumed.stderr
    assert len(assert_whole_rows(run_dir / "progress.csv", PROGRESS_COLUMNS)) == 9


def test_ppg_viz_train_on_a_folder_it_cannot_write_at_start_up_exits_4(disk: Path) -> None:
    """A folder that cannot be written when the run starts (new or resumed) is the disk's fault,
    said in one line with exit code 4 as mid-run; not bad input (2), which it was."""
    flags = ["--no-viewer", "--no-control-room", "--no-open"]
    resumable = disk / "resumable"
    Trainer(dataclasses.replace(config(), epochs=1), run_dir=resumable).run()
    remount(disk, "ro")
    try:
        new = ppg_viz("train", "--env", ENV, "--epochs", "1", *flags, "--out", str(disk / "new"))
        resumed = ppg_viz("train", "--resume", str(resumable), *flags)
    finally:
        remount(disk, "rw")
    for result, fragments in [
        (new, ("read-only file system while writing the folder itself", "no checkpoint yet")),
        (resumed, ("read-only file system while writing config.json", "checkpoints/last.pt keeps epoch 0")),
    ]:
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 4 and len(lines) == 1, result.stderr
        assert lines[0].startswith("ppg-viz: run folder ") and "Traceback" not in result.stderr
        for fragment in fragments:
            assert fragment in lines[0], lines[0]
    assert not (disk / "new").exists()


def test_a_plane_logger_whose_disk_fills_stops_recording_in_one_line_and_the_loop_goes_on(
    disk: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """A library's loop writes its folder through the same RunFiles and streams: a full disk
    stops the recording with one line, never the user's training (nothing raises, nothing
    waits on rerun's failed file sink), and progress.csv keeps whole rows."""
    import torch

    import ppg_viz
    from ppg_core.progress_tables import MINIBATCH_COLUMNS

    plane = ppg_viz.PlaneLogger(disk / "run", clip_range=0.2, source="custom")
    generator = torch.Generator().manual_seed(0)
    started = time.monotonic()
    for rollout in range(5):
        if rollout == 2:
            fill(disk)
        advantages, old = torch.randn(64, generator=generator), torch.randn(64, generator=generator)
        plane.rollout(advantages=advantages, log_prob_old=old)  # the loop goes on: nothing raises
        for indices in torch.arange(64).split(16):
            plane.step(indices=indices, advantages=advantages[indices], log_prob=old[indices])
    plane.close()
    assert time.monotonic() - started < 60, "the logger waited on the full disk"
    assert plane.stopped_because is not None and plane.stopped_because.startswith(f"run folder {disk / 'run'}: ")
    said = [line for line in capfd.readouterr().err.splitlines() if line.startswith("ppg-viz: recording stopped")]
    assert len(said) == 1 and "training goes on" in said[0], said
    rows = assert_whole_rows(disk / "run" / "progress.csv", MINIBATCH_COLUMNS)
    assert [row[0] for row in rows[1:]] == [str(epoch) for epoch in range(len(rows) - 1)] and len(rows) >= 3
