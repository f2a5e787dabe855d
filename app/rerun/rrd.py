"""Checking and reading ``.rrd`` files back, with rerun's own reader.

An ``.rrd`` is a 12-byte header (``RRF2``, version, options) followed by framed messages
(a 16-byte header: kind and payload length, then the payload). A run killed with SIGKILL
leaves a file whose last message may be cut: :func:`check_rrd` finds the last whole
message, and :func:`readable_path` hands the reader (or the viewer) that whole prefix.
"""

from __future__ import annotations

import struct
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

MAGIC = b"RRF2"
FILE_HEADER_BYTES = 12
MESSAGE_HEADER_BYTES = 16
FOOTER_TRAILER_BYTES = 32
"""A closed file ends with a fixed trailer after its last message, ending in ``RRF2FOOT`` + u32."""
FOOTER_MARKER = b"RRF2FOOT"


class RrdError(ValueError):
    """A path that is not a readable .rrd; the message names the fix."""


@dataclass(frozen=True)
class RrdCheck:
    path: Path
    total_bytes: int
    whole_bytes: int
    """Bytes up to the end of the last whole message."""
    messages: int

    @property
    def truncated(self) -> bool:
        return self.whole_bytes < self.total_bytes


def check_rrd(path: Path) -> RrdCheck:
    """Raise :class:`RrdError` for a missing, empty or non-rrd file; report a cut one."""
    if not path.exists():
        raise RrdError(f"{path}: no such file; pass a run's run.rrd (runs/<run>/run.rrd)")
    if not path.is_file():
        raise RrdError(f"{path} is a folder; pass the .rrd file inside it (for a run folder: {path / 'run.rrd'})")
    size = path.stat().st_size
    if size == 0:
        raise RrdError(f"{path} is empty: the run wrote nothing; replay another file")
    with open(path, "rb") as handle:
        header = handle.read(FILE_HEADER_BYTES)
        if header[:4] != MAGIC:
            raise RrdError(f"{path} is not a rerun .rrd file (it does not start with {MAGIC.decode()}); pass a run.rrd")
        position, messages = FILE_HEADER_BYTES, 0
        while position + MESSAGE_HEADER_BYTES <= size:
            handle.seek(position)
            _, length = struct.unpack("<QQ", handle.read(MESSAGE_HEADER_BYTES))
            if position + MESSAGE_HEADER_BYTES + length > size:
                break
            position += MESSAGE_HEADER_BYTES + length
            messages += 1
        if size - position == FOOTER_TRAILER_BYTES:
            handle.seek(position)
            if FOOTER_MARKER in handle.read(FOOTER_TRAILER_BYTES):
                position = size  # a properly closed file: nothing is cut
    if messages == 0:
        raise RrdError(f"{path} holds no whole message (cut after {size} bytes): nothing to replay")
    return RrdCheck(path, size, position, messages)


def readable_path(check: RrdCheck) -> Path:
    """The file itself if whole, else a temporary copy of its whole messages."""
    if not check.truncated:
        return check.path
    with open(check.path, "rb") as source:
        data = source.read(check.whole_bytes)
    with tempfile.NamedTemporaryFile(prefix=f"{check.path.stem}-whole-", suffix=".rrd", delete=False) as handle:
        handle.write(data)
    return Path(handle.name)


@dataclass(frozen=True)
class RunLog:
    """A run read back: the kept plane snapshots and every scalar."""

    points: pd.DataFrame
    """One row per kept snapshot: update, epoch, iteration, env_steps, and the arrays
    ``advantage`` (x), ``log_ratio`` (y), ``class_id``, ``ratio``."""
    scalars: pd.DataFrame
    """Long format: path (e.g. ``kl/k1``), update, epoch, iteration, env_steps, value."""
    events: pd.DataFrame
    """update, epoch, iteration, text."""

    def snapshot(self, update: int) -> tuple[np.ndarray, np.ndarray]:
        """``(A [N], d [N])`` of one kept snapshot."""
        row = self.points.loc[self.points["update"] == update].iloc[0]
        return row["advantage"], row["log_ratio"]

    def scalar(self, path: str) -> pd.DataFrame:
        """One scalar's rows, in update order (e.g. ``run.scalar("kl/k1")``)."""
        return self.scalars[self.scalars["path"] == path].sort_values(["update", "epoch"]).reset_index(drop=True)


TIMELINES = ("update", "epoch", "iteration", "env_steps", "pass", "minibatch")


def read_run(path: Path) -> RunLog:
    """Read a run.rrd (whole or cut) into pandas, with ``rerun.chunk.RrdReader``."""
    from rerun.chunk import RrdReader

    check = check_rrd(Path(path))
    point_rows: list[dict[str, object]] = []
    scalar_rows: list[dict[str, object]] = []
    event_rows: list[dict[str, object]] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a cut file has no footer: rerun warns and scans it whole
        chunks = list(RrdReader(str(readable_path(check))).stream())
    for chunk in chunks:
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        names = set(batch.schema.names)
        columns = {name: batch.column(name).to_pylist() for name in names if name in TIMELINES}
        if entity == "plane/points" and "Points2D:positions" in names:
            positions = batch.column("Points2D:positions").to_pylist()
            class_ids = (
                batch.column("Points2D:class_ids").to_pylist()
                if "Points2D:class_ids" in names
                else [None] * batch.num_rows
            )
            for row in range(batch.num_rows):
                xy = np.asarray(positions[row], dtype=np.float32).reshape(-1, 2)
                # r = exp(d) from the stored d, in float32 as the recorder computed it (schema 2 and 3
                # files also hold it by name; schema 4 keeps d once, as the position's y).
                point_rows.append(
                    {
                        **{name: values[row] for name, values in columns.items()},
                        "advantage": xy[:, 0],
                        "log_ratio": xy[:, 1],
                        "class_id": np.asarray(class_ids[row] or [], dtype=np.uint16),
                        "ratio": np.exp(xy[:, 1]),
                    }
                )
        elif "Scalars:scalars" in names:
            values = batch.column("Scalars:scalars").to_pylist()
            for row in range(batch.num_rows):
                if values[row]:
                    scalar_rows.append(
                        {
                            "path": entity,
                            **{name: column[row] for name, column in columns.items()},
                            "value": values[row][0],
                        }
                    )
        elif entity == "run/events" and "TextLog:text" in names:
            texts = batch.column("TextLog:text").to_pylist()
            for row in range(batch.num_rows):
                event_rows.append({**{name: column[row] for name, column in columns.items()}, "text": texts[row][0]})
    points = pd.DataFrame(point_rows)
    if not points.empty:
        points = points.sort_values("update").reset_index(drop=True)
    return RunLog(points=points, scalars=pd.DataFrame(scalar_rows), events=pd.DataFrame(event_rows))
