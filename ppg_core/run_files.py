"""The run folder: config.json, progress.csv, timing.csv, events.jsonl and checkpoints.

Layout (all written by the trainer, at the end of each epoch, before it reports the epoch):

- ``config.json``: the TrainConfig, plus package versions.
- ``progress.csv``: one row per epoch, Spinning Up's columns plus ours. It holds no wall
  time, so that the same seed, ``--num-envs`` and machine give a byte-identical file.
- ``timing.csv``: per epoch, the wall-clock columns: Time, EpochSecs, StepsPerSecond;
  EpochSecs's parts RolloutSecs and UpdateSecs (the rest is saving and observers), and
  UpdateSecs's PolicySecs and ValueSecs, which run side by side.
- ``events.jsonl``: every event (early stops, control changes, checkpoints, NaN guard).
- ``batches/epoch_XXXXX.pt``: for the first and every k-th epoch, the roll-out batch,
  theta_old and the policy optimizer's state before the first step (the what-if lab's input).
- ``checkpoints/last.pt``: always the latest finished epoch (atomically replaced), so a
  run killed with SIGKILL loses at most the epoch in flight; ``checkpoints/epoch_XXXXX.pt``
  every ``checkpoint_every`` epochs. Checkpoints hold tensors and plain numbers only and
  are read with ``torch.load(weights_only=True)``: opening one never runs code from it.

Every write is whole or absent, so a full, read-only or unwritable folder never leaves a
half-written file: checkpoints, kept batches and config.json are written to ``NAME.tmp``,
fsync'd and renamed over ``NAME`` (``os.replace``); a row of progress.csv, timing.csv or
events.jsonl is appended in one write and fsync'd, and cut back off if the write fails.
Any such failure raises :class:`RunFolderError`, one line that says what could not be
written, what the last checkpoint keeps and how to go on.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
from collections.abc import Iterator
from dataclasses import asdict
from datetime import datetime
from pathlib import Path
from typing import Any

from ppg_core.config import ConfigError, TrainConfig
from ppg_core.progress_tables import TIMING_COLUMNS, TRAINER_COLUMNS, TRAINER_TABLE, ProgressTable
from ppg_core.records import EventRecord, RolloutRecord

CHECKPOINT_FORMAT = 1

PROGRESS_COLUMNS = TRAINER_COLUMNS
_OLDER_TIMING_WIDTH = 4
"""timing.csv's rows before it had the phase columns: a resume keeps them."""


class RunFolderError(ConfigError):
    """The run folder cannot be written (full, read-only, no permission): the run must stop.

    Nothing is half-written: the file being written is absent or as it was before, and
    ``checkpoints/last.pt`` still loads. The message is one line that names the folder, the
    cause, the file, what ``last.pt`` keeps and how to continue. A :class:`ConfigError`, so
    that the CLI, which turns those into one line, does so for this too.
    """

    def __init__(self, message: str, *, errno_code: int | None) -> None:
        super().__init__(message)
        self.errno_code = errno_code
        """The failed call's errno (``errno.ENOSPC``, ``errno.EROFS``, ...), if it had one."""


# What each errno means for the user and what to do about it; others use the OS's wording.
_CAUSES = {
    errno.ENOSPC: ("no space left on device", "free some space"),
    errno.EDQUOT: ("disk quota exceeded", "free some space or raise the quota"),
    errno.EROFS: ("read-only file system", "make the file system writable"),
    errno.EACCES: ("permission denied", "make the folder writable"),
    errno.EPERM: ("operation not permitted", "make the folder writable"),
}


def default_run_dir(config: TrainConfig, root: Path = Path("runs")) -> Path:
    """runs/<env>_<algo>_s<seed>_<YYYYmmdd-HHMMSS>, made unique if needed."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{config.env}_{config.algo}_s{config.seed}_{stamp}"
    candidate, suffix = base, 1
    while candidate.exists():
        candidate = base.with_name(f"{base.name}-{suffix}")
        suffix += 1
    return candidate


class RunFiles:
    """Owns one run folder. Create with :meth:`create` (new run) or :meth:`open` (resume)."""

    def __init__(self, run_dir: Path, table: ProgressTable = TRAINER_TABLE) -> None:
        self.run_dir = run_dir
        self.table = table
        """The producer's progress.csv (and timing.csv): :mod:`ppg_core.progress_tables`."""
        self.checkpoint_dir = run_dir / "checkpoints"
        self.checkpoint_epochs_done: int | None = None
        """Epochs ``checkpoints/last.pt`` holds, once this object saved or loaded it (for errors)."""
        self._unsaved_rows: tuple[int, int, int] | None = None
        """(epoch, progress.csv's and timing.csv's sizes before its rows) until its checkpoint is saved."""

    # ---- opening ---------------------------------------------------------------------------

    @classmethod
    def create(cls, run_dir: Path, config: TrainConfig, versions: dict[str, str]) -> RunFiles:
        """A new run. Refuses an existing non-empty folder: nothing is ever overwritten."""
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise ConfigError(
                f"--out {run_dir} exists and is not empty: pick a new folder, or continue that run with --resume {run_dir}"
            )
        files = cls.create_folder(run_dir, {"config": config.to_dict(), "versions": versions})
        with files._writing(files.checkpoint_dir):
            files.checkpoint_dir.mkdir()
        return files

    @classmethod
    def create_folder(cls, run_dir: Path, config_json: dict[str, Any], table: ProgressTable = TRAINER_TABLE) -> RunFiles:
        """A new run folder of any producer: ``config.json`` and the table's CSV headers, each
        written whole. The folder must be new or empty (callers refuse an existing one first)."""
        files = cls(run_dir, table)
        with files._writing(run_dir):
            run_dir.mkdir(parents=True, exist_ok=True)
        files._write_atomically(run_dir / "config.json", json.dumps(config_json, indent=2, default=str).encode())
        files._write_atomically(run_dir / "progress.csv", _csv_line(table.columns))
        if table.timing_columns is not None:
            files._write_atomically(run_dir / "timing.csv", _csv_line(table.timing_columns))
        return files

    @classmethod
    def read_config(cls, run_dir: Path) -> TrainConfig:
        path = run_dir / "config.json"
        if not path.is_file():
            raise ConfigError(f"--resume {run_dir}: no config.json there; is this a ppg-viz run folder?")
        try:
            data = json.loads(path.read_text())
            return TrainConfig.from_dict(data["config"])
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise ConfigError(
                f"--resume {run_dir}: config.json is unreadable ({error}); restore it or start a new run"
            ) from error

    def write_config(self, config: TrainConfig, versions: dict[str, str]) -> None:
        payload = {"config": config.to_dict(), "versions": versions}
        self._write_atomically(self.run_dir / "config.json", json.dumps(payload, indent=2).encode())

    # ---- per-epoch files -------------------------------------------------------------------

    def append_epoch(self, record: RolloutRecord) -> None:
        """One row to progress.csv and, where the producer has one, one to timing.csv: both or neither."""
        progress = self.run_dir / "progress.csv"
        size_before = self._append_whole(progress, _csv_line(self.table.row(record)))
        if self.table.timing_row is None:
            return
        try:
            timing_size_before = self._append_whole(self.run_dir / "timing.csv", _csv_line(self.table.timing_row(record)))
        except RunFolderError:
            _cut_back(progress, size_before)
            raise
        self._unsaved_rows = (record.epoch, size_before, timing_size_before)

    def append_event(self, event: EventRecord) -> None:
        self._append_whole(self.run_dir / "events.jsonl", (json.dumps(asdict(event)) + "\n").encode())

    def truncate_to(self, epochs_done: int) -> None:
        """Drop rows of epochs after the last checkpoint (a kill between CSV and checkpoint),
        and any partial last row a crash of the machine can leave despite the whole writes.

        events.jsonl loses the events the resumed run writes again: those of the epochs it
        redoes (:data:`REDONE_EVENT_KINDS` of epoch ``epochs_done`` on). What happened to the
        run rather than in an epoch's work (resumes, a worker's death, a lost live view, a
        NaN guard) is not redone, so it stays.
        """
        for name, columns in (("progress.csv", TRAINER_COLUMNS), ("timing.csv", TIMING_COLUMNS)):
            path = self.run_dir / name
            if not path.exists():
                continue
            rows = list(csv.reader(io.StringIO(_whole_lines(path.read_bytes()).decode())))
            widths = {len(columns), _OLDER_TIMING_WIDTH} if columns is TIMING_COLUMNS else {len(columns)}
            kept = [list(columns)] + [
                row for row in rows[1:] if len(row) in widths and row[0].isdigit() and int(row[0]) < epochs_done
            ]
            buffer = io.StringIO()
            csv.writer(buffer).writerows(kept)
            data = buffer.getvalue().encode()
            if data != path.read_bytes():
                self._write_atomically(path, data)
        events = self.run_dir / "events.jsonl"
        if events.exists():
            data = events.read_bytes()
            kept_events = b"".join(
                line for line in _whole_lines(data).splitlines(keepends=True) if not _redone(line, epochs_done)
            )
            if kept_events != data:
                self._write_atomically(events, kept_events)

    # ---- kept batches (the what-if lab's input) ---------------------------------------------

    def batch_path(self, epoch: int) -> Path:
        return self.run_dir / "batches" / f"epoch_{epoch:05d}.pt"

    def save_batch(self, epoch: int, state: dict[str, Any]) -> Path:
        """``batches/epoch_XXXXX.pt``: tensors and numbers only, like the checkpoints."""
        path = self.batch_path(epoch)
        with self._writing(path.parent):
            path.parent.mkdir(exist_ok=True)
        self._write_atomically(path, _torch_bytes({"format": CHECKPOINT_FORMAT, **state}))
        return path

    # ---- checkpoints -----------------------------------------------------------------------

    def save_checkpoint(self, state: dict[str, Any], *, epoch: int, keep_numbered: bool) -> Path:
        """Write ``last.pt`` atomically (and ``epoch_XXXXX.pt`` if asked, atomically too);
        ``epoch`` is the number of epochs done."""
        data = _torch_bytes({"format": CHECKPOINT_FORMAT, **state})
        last = self.checkpoint_dir / "last.pt"
        unsaved, self._unsaved_rows = self._unsaved_rows, None
        try:
            self._write_atomically(last, data)
        except RunFolderError:
            # The epoch's rows go too, so that progress.csv ends where last.pt does.
            if unsaved is not None and unsaved[0] == epoch - 1:
                _cut_back(self.run_dir / "progress.csv", unsaved[1])
                _cut_back(self.run_dir / "timing.csv", unsaved[2])
            raise
        self.checkpoint_epochs_done = epoch
        if keep_numbered:
            self._write_atomically(self.checkpoint_dir / f"epoch_{epoch:05d}.pt", data)
        return last

    def load_checkpoint(self) -> dict[str, Any]:
        """The latest checkpoint, read in torch's weights-only mode."""
        path = self.checkpoint_dir / "last.pt"
        if not path.is_file():
            raise ConfigError(
                f"--resume {self.run_dir}: no checkpoints/last.pt; the run ended before its first epoch, start it anew"
            )
        import torch  # here, not at the top: the CLI reads a run's config and checks its flags without torch

        try:
            state = torch.load(path, weights_only=True, map_location="cpu")
        except Exception as error:
            raise ConfigError(
                f"--resume {self.run_dir}: checkpoint {path.name} is corrupt ({type(error).__name__}); "
                "restore it from checkpoints/epoch_*.pt (copy one to last.pt) or start a new run"
            ) from error
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ConfigError(
                f"--resume {self.run_dir}: {path.name} is not a ppg-viz checkpoint of format {CHECKPOINT_FORMAT}"
            )
        self.checkpoint_epochs_done = int(state.get("epochs_done", 0))
        return state

    # ---- whole writes ----------------------------------------------------------------------

    def _write_atomically(self, path: Path, data: bytes) -> None:
        """``path`` holds ``data`` afterwards, or is as it was: written to ``NAME.tmp``, fsync'd,
        then renamed over ``path`` (a rename within a folder is atomic on POSIX)."""
        temporary = path.with_name(path.name + ".tmp")
        with self._writing(path):
            try:
                with open(temporary, "wb", buffering=0) as handle:
                    _write_all(handle, data)
                    os.fsync(handle.fileno())
                os.replace(temporary, path)
            except BaseException:
                with contextlib.suppress(OSError):
                    temporary.unlink(missing_ok=True)
                raise
            _fsync_folder(path.parent)

    def _append_whole(self, path: Path, line: bytes) -> int:
        """Append ``line`` in one unbuffered write and fsync it; if that fails, cut the file back
        to its size before, so it ends with a whole row. Returns that size."""
        with self._writing(path), open(path, "ab", buffering=0) as handle:
            size_before = handle.seek(0, os.SEEK_END)
            try:
                _write_all(handle, line)
                os.fsync(handle.fileno())
            except OSError:
                with contextlib.suppress(OSError):
                    handle.truncate(size_before)
                raise
        return size_before

    @contextlib.contextmanager
    def _writing(self, path: Path) -> Iterator[None]:
        """Turn an OSError while writing ``path`` into a one-line :class:`RunFolderError`."""
        try:
            yield
        except OSError as error:
            raise self._folder_error(error, path) from error

    def _folder_error(self, error: OSError, path: Path) -> RunFolderError:
        cause, fix = _CAUSES.get(error.errno or -1, (error.strerror or str(error), "fix the folder"))
        if path == self.run_dir:
            name = "the folder itself"
        elif path.is_relative_to(self.run_dir):
            name = str(path.relative_to(self.run_dir))
        else:
            name = str(path)
        kept = self.checkpoint_epochs_done
        if kept is None or kept == 0:
            then = f"no checkpoint yet; {fix}, then start the run anew in an empty folder"
        else:
            then = f"checkpoints/last.pt keeps epoch {kept - 1}; {fix}, then continue with: ppg-viz train --resume {self.run_dir}"
        message = f"run folder {self.run_dir}: {cause} while writing {name}; nothing is half-written, {then}"
        return RunFolderError(message.replace("\n", " "), errno_code=error.errno)


REDONE_EVENT_KINDS = frozenset({"early_stop", "control", "checkpoint"})
"""Events that are part of an epoch's work, written again when a resume redoes that epoch:
its early stops, the control change applied at its start (a checkpoint before the epoch
does not hold it) and its numbered checkpoint (``epoch`` names the epoch it saved)."""


def _redone(line: bytes, epochs_done: int) -> bool:
    """Whether ``line`` of events.jsonl is an event of an epoch a resume from ``epochs_done`` redoes."""
    try:
        event = json.loads(line)
    except ValueError:
        return False  # not ours to judge: kept as it is
    if not isinstance(event, dict) or not isinstance(event.get("epoch"), int):
        return False
    return event.get("kind") in REDONE_EVENT_KINDS and event["epoch"] >= epochs_done


def check_run_dir(run_dir: Path) -> dict[str, Any]:
    """The folder's config.json (what ``ppg-viz open`` shows), or a :class:`ConfigError` saying what the folder lacks."""
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run folder; pass the folder a ppg-viz train run wrote (runs/...)")
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise ConfigError(f"{run_dir} has no config.json: it is not a ppg-viz run folder")
    try:
        return json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise ConfigError(f"{config_path} is not valid JSON ({error.msg}); the folder is damaged") from None


def _torch_bytes(payload: dict[str, Any]) -> bytes:
    """Serialized in memory first, so a failed write is a plain OSError with its errno
    (torch's own file writer reports a full disk as a RuntimeError without one)."""
    import torch

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


def _csv_line(values: tuple[str, ...] | list[str]) -> bytes:
    buffer = io.StringIO()
    csv.writer(buffer).writerow(values)
    return buffer.getvalue().encode()


def _write_all(handle: io.RawIOBase, data: bytes) -> None:
    """An unbuffered write can be short (a disk filling up writes what fits and says so
    only on the next call), so write until all is written or an OSError says why not."""
    view = memoryview(data)
    while view:
        written = handle.write(view)
        if not written:
            raise OSError(errno.EIO, "the file took no bytes")
        view = view[written:]


def _cut_back(path: Path, size: int) -> None:
    with contextlib.suppress(OSError):
        os.truncate(path, size)


def _whole_lines(data: bytes) -> bytes:
    """``data`` up to and with its last newline."""
    return data[: data.rfind(b"\n") + 1]


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable; some file systems cannot fsync a folder."""
    with contextlib.suppress(OSError):
        descriptor = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)
