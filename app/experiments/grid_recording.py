"""A grid's rerun layout: every run's per-epoch curves, and its latest plane (docs/recording.md).

One layout for the three recordings of a grid: the live view ``ppg-viz grid`` serves and its
``GRID_DIR/grid.rrd`` (both written by :mod:`ppg_viz.experiments.grid_live`), and the report's
``GRID_DIR/report/grid.rrd`` (:func:`write_grid_recording`).

Entities ``runs/<env>/<algo>/s<seed>/<metric>`` for the metrics of :data:`METRICS`, on the
timelines ``env_steps`` and ``epoch``; the blueprint has one time-series view per env and
metric holding every algo's and seed's line, coloured by algo, so PPG, PPO and VPG overlay.
Each run's latest plane is under ``runs/<env>/<algo>/s<seed>/plane`` (drawn as a single run's
``plane``: the same class colours, annotation, axes and clip lines), one tab per run.
``ppg-viz replay GRID_DIR/report/grid.rrd`` opens it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb

from ppg_core.algorithms import algorithm

from ..plane_geometry import PlaneLines
from ..rerun.blueprint import curves, plane_bounds
from ..rerun.plane import label_points, log_clip, log_plane_frame
from ..rerun.streams import APPLICATION_ID, Stream
from .grid_plane import LatestPlane
from .manifest import RunKey

METRICS: dict[str, str] = {"return": "AverageEpRet", "entropy": "Entropy", "kl": "KL"}
"""Entity name -> progress.csv column: the average training return, the policy's entropy, k1 KL."""

ALGO_COLOURS: dict[str, tuple[int, int, int]] = {
    "ppg": (31, 119, 180),
    "ppo": (255, 127, 14),
    "vpg": (44, 160, 44),
    "ppg-nclip": (214, 39, 40),
    "ppo-nclip": (148, 103, 189),
}
"""matplotlib's tab10 colours, as the report's figures use (the paper's Fig. 6: PPG blue, PPO orange)."""

STATUS_PATH = "grid/status"
"""A static TextDocument: every run's state (queued, running, retried, failed, done), its attempt and last error."""
EVENTS_PATH = "grid/events"
"""A TextLog: grid.log's lines (done, retry, failed) and the live view's own losses, at the run's env_steps and epoch."""


def run_root(key: RunKey) -> str:
    """``runs/<env>/<algo>/s<seed>``: every entity of one run."""
    return f"runs/{key.env}/{key.algo}/s{key.seed}"


def entity_path(key: RunKey, metric: str) -> str:
    return f"{run_root(key)}/{metric}"


def plane_root(key: RunKey) -> str:
    return f"{run_root(key)}/plane"


def algo_colour(algo: str) -> tuple[int, int, int]:
    return ALGO_COLOURS.get(algo, (120, 120, 120))


METRIC_NAMES: dict[str, str] = {"return": "average return", "entropy": "entropy", "kl": "k1 KL"}
"""What each metric's panel is named for (:data:`METRICS`)."""
ALGO_COLOUR_NAMES: dict[str, str] = {
    "ppg": "blue",
    "ppo": "orange",
    "vpg": "green",
    "ppg-nclip": "red",
    "ppo-nclip": "purple",
}
"""The words for :data:`ALGO_COLOURS`, for the panels' names (the curves draw no legend)."""


def colour_key(algos: list[str]) -> str:
    """``ppg blue, vpg green``: which line colour is which algo."""
    return ", ".join(f"{algo} {ALGO_COLOUR_NAMES.get(algo, 'grey')}" for algo in algos)


def grid_blueprint(keys: list[RunKey]) -> rrb.Blueprint:
    """One column of curve views per env (its metrics one above the other, every run of that env
    in each), on the whole env_steps timeline; beside them one plane tab per run (its latest
    plane), the runs' states and the grid's events. The first view of a column names the algos'
    colours."""
    envs = sorted({key.env for key in keys})
    present = {key.algo for key in keys}
    algos = [algo for algo in ALGO_COLOURS if algo in present] + sorted(present - set(ALGO_COLOURS))
    columns = [
        rrb.Vertical(
            *(
                curves(
                    f"{env} {METRIC_NAMES[metric]}" + (f": {colour_key(algos)}" if index == 0 else ""),
                    contents=[entity_path(key, metric) for key in keys if key.env == env],
                )
                for index, metric in enumerate(METRICS)
            )
        )
        for env in envs
    ]
    # Origin "/" so that the flip-and-magnify transform at each run's plane applies (app/rerun/blueprint.py).
    planes = [
        rrb.Spatial2DView(
            name=f"{key.algo} s{key.seed} {key.env}",
            origin="/",
            contents=f"/{plane_root(key)}/**",
            background=(255, 255, 255, 255),
            visual_bounds=plane_bounds(),
        )
        for key in keys
    ]
    side = rrb.Vertical(
        rrb.Tabs(*planes, name="latest plane of each run"),
        rrb.Tabs(
            rrb.TextDocumentView(origin=STATUS_PATH, name="runs"),
            rrb.TextLogView(origin=EVENTS_PATH, name="events"),
        ),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Grid(*columns), side, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="env_steps", play_state="following"),
        collapse_panels=False,
    )


def log_run_styles(recording: Stream, key: RunKey, *, plane_frame: bool = True) -> None:
    """A run's fixed parts (static): its curves' colour and name, and (``plane_frame``) its plane's
    annotation, transform and axes."""
    for metric in METRICS:
        recording.log(
            entity_path(key, metric),
            rr.SeriesLines(colors=[algo_colour(key.algo)], names=[f"{key.algo} s{key.seed}"]),
            static=True,
        )
    if plane_frame:
        log_plane_frame(recording, root=plane_root(key))


def send_run_rows(
    recording: Stream,
    key: RunKey,
    *,
    epochs: np.ndarray,
    env_steps: np.ndarray,
    values: Mapping[str, np.ndarray],
) -> None:
    """Rows of a run's curves: ``[rows]`` epochs, env steps and each metric of :data:`METRICS` (as ``values``)."""
    indexes = [rr.TimeColumn("env_steps", sequence=env_steps), rr.TimeColumn("epoch", sequence=epochs)]
    for metric in METRICS:
        recording.send_columns(
            entity_path(key, metric), indexes=indexes, columns=rr.Scalars.columns(scalars=values[metric])
        )


def set_run_time(recording: Stream, *, epoch: int, env_steps: int) -> None:
    recording.set_time("epoch", sequence=epoch)
    recording.set_time("env_steps", sequence=env_steps)


def plane_label(key: RunKey, plane: LatestPlane, note: str = "") -> str:
    """What a run's plane says of itself: whose, which snapshot, how much of it, and the run's state."""
    shown = int(plane.log_ratio.shape[0])
    text = f"{key.algo} s{key.seed}: epoch {plane.epoch}, iteration {plane.iteration}"
    if shown < plane.points_total:
        text += f" ({shown} of {plane.points_total} points)"
    return f"{text}; {note}" if note else text


def log_run_plane(
    recording: Stream, key: RunKey, plane: LatestPlane, *, note: str = "", clip_lines: bool = True
) -> None:
    """A run's plane at its epoch and env steps: the points by class, the label, and (``clip_lines``) its clip lines."""
    root = plane_root(key)
    set_run_time(recording, epoch=plane.epoch, env_steps=plane.env_steps)
    if clip_lines:
        log_clip(recording, PlaneLines.of_settings(algorithm(plane.algo).clip_rule, plane.settings), root=root)
    recording.log(
        f"{root}/points",
        rr.Points2D(
            np.stack([plane.advantages, plane.log_ratio], axis=1),
            class_ids=plane.class_ids().astype(np.uint16),
            radii=[-1.6],
        ),
    )
    log_plane_label(recording, key, plane_label(key, plane, note))


def log_plane_label(recording: Stream, key: RunKey, text: str) -> None:
    recording.log(
        f"{plane_root(key)}/label",
        rr.Points2D(**label_points([text])),
    )


def write_grid_recording(
    path: Path, progress: dict[RunKey, pd.DataFrame], planes: Mapping[RunKey, LatestPlane] | None = None
) -> Path:
    """Write ``path`` from each run's progress.csv rows (runs with no rows are left out) and latest plane."""
    keys = sorted(key for key, frame in progress.items() if not frame.empty)
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=f"grid-{path.parent.parent.name}")
    recording.save(str(path), default_blueprint=grid_blueprint(keys))
    recording.send_recording_name(f"grid {path.parent.parent.name}")
    for key in keys:
        frame, plane = progress[key], (planes or {}).get(key)
        log_run_styles(recording, key, plane_frame=plane is not None)
        send_run_rows(
            recording,
            key,
            epochs=frame["Epoch"].to_numpy(),
            env_steps=frame["TotalEnvInteracts"].to_numpy(),
            values={metric: frame[column].to_numpy(dtype=np.float64) for metric, column in METRICS.items()},
        )
        if plane is not None:
            log_run_plane(recording, key, plane)
    recording.flush()
    recording.disconnect()
    return path
