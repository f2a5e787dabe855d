"""A grid run's latest plane, as a small file in its run folder: ``plane_latest.npz``.

A grid's runs are headless Ray tasks; the grid's driver shows each run's latest plane in its
live view (:mod:`ppg_viz.experiments.grid_live`) without any network from the tasks: each task
runs a :class:`PlaneFileWriter` that, once per epoch, writes the epoch's last snapshot (the
points after the last policy step) into the run folder, which the driver reads from the
storage it shares with every node (the grid checks that it does). The file is written to
``plane_latest.npz.tmp`` and renamed over ``plane_latest.npz`` (``os.replace``), so a reader
sees a whole epoch's file or the one before, never half of one.

Arrays (``np.savez``, no pickles): ``advantages`` and ``log_ratio`` (``[n]`` float32, an even
subsample of the epoch's points, at most :data:`PLANE_POINTS`), and the scalars ``epoch``,
``iteration``, ``env_steps``, ``points_total``, ``upper``, ``lower``, ``clip_ratio`` (the settings
in force) and ``algo`` (a string). This module imports nothing of rerun's.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppg_core.algorithms import algorithm
from ppg_core.plane import classify_points, even_subsample
from ppg_core.records import BaseObserver, EpochRecord, IterationRecord, RunInfo
from ppg_core.settings import Settings

PLANE_FILE = "plane_latest.npz"
PLANE_POINTS = 1000
"""Points kept of an epoch's cloud: as many as a single run's live view shows of an epoch its file
keeps no cloud of (32 KB for a 4000-sample epoch would be 8 KB here, for every run of the grid)."""


@dataclass(frozen=True)
class LatestPlane:
    """The last snapshot of a run's latest finished epoch, as :class:`PlaneFileWriter` wrote it."""

    epoch: int
    iteration: int
    """The policy iterations the epoch took (the snapshot after its last step)."""
    env_steps: int
    points_total: int
    """The epoch's samples; ``advantages`` holds at most :data:`PLANE_POINTS` of them."""
    algo: str
    settings: Settings
    """The clip bounds in force (u_b, l_b, PPO's eps), so the points can be classified alone."""
    advantages: np.ndarray
    """``[n]`` float32 A-hat, the x of every point."""
    log_ratio: np.ndarray
    """``[n]`` float32 d = log pi - log pi_old after the epoch's last step, the y of every point."""

    def class_ids(self) -> np.ndarray:
        """``[n]`` the class id of every point under the run's own clip rule (:func:`ppg_core.plane.classify_points`)."""
        upper, lower = algorithm(self.algo).clip_rule.thresholds(self.settings)  # type: ignore[arg-type]
        return classify_points(self.advantages, self.log_ratio, upper_line=upper, lower_line=lower)


def write_plane_file(run_dir: Path, record: IterationRecord, algo: str, *, max_points: int = PLANE_POINTS) -> Path:
    """Write ``record``'s plane (an even subsample of ``max_points``) to ``run_dir/plane_latest.npz``, atomically."""
    count = int(record.log_ratio.shape[0])
    chosen = even_subsample(count, max_points)
    if chosen is None:
        chosen = np.arange(count)
    path = run_dir / PLANE_FILE
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as handle:
        np.savez(
            handle,
            advantages=np.asarray(record.advantages, np.float32)[chosen],
            log_ratio=np.asarray(record.log_ratio, np.float32)[chosen],
            epoch=record.epoch,
            iteration=record.iteration,
            env_steps=record.env_steps,
            points_total=int(record.log_ratio.shape[0]),
            upper=record.settings.upper,
            lower=record.settings.lower,
            clip_ratio=record.settings.clip_ratio,
            algo=algo,
        )
    os.replace(temporary, path)
    return path


def read_plane_file(path: Path) -> LatestPlane | None:
    """The plane in ``path``, or None when there is none yet (or it cannot be read: the next epoch's replaces it)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return LatestPlane(
                epoch=int(data["epoch"]),
                iteration=int(data["iteration"]),
                env_steps=int(data["env_steps"]),
                points_total=int(data["points_total"]),
                algo=str(data["algo"]),
                settings=Settings(
                    upper=float(data["upper"]), lower=float(data["lower"]), clip_ratio=float(data["clip_ratio"])
                ),
                advantages=data["advantages"],
                log_ratio=data["log_ratio"],
            )
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


class PlaneFileWriter(BaseObserver):
    """Keeps the run folder's ``plane_latest.npz`` at the latest finished epoch (a grid task's observer).

    It keeps a reference to each epoch's last snapshot and writes it when the epoch ends (about a
    millisecond for 1000 points). Wrap it in a :class:`ppg_core.records.QueuedObserver`: it does I/O,
    on storage that may be a cluster's network file system.
    """

    def __init__(self, run_dir: Path, *, max_points: int = PLANE_POINTS) -> None:
        self.run_dir = run_dir
        self.max_points = max_points
        self._algo = ""
        self._last: IterationRecord | None = None

    def on_run_start(self, info: RunInfo) -> None:
        self._algo = info.algo or info.producer.clip_rule

    def on_iteration(self, record: IterationRecord) -> None:
        self._last = record  # the epoch's last one is its final snapshot (after the last step)

    def on_epoch(self, record: EpochRecord) -> None:
        last, self._last = self._last, None
        if last is not None and last.epoch == record.epoch:
            write_plane_file(self.run_dir, last, self._algo, max_points=self.max_points)
