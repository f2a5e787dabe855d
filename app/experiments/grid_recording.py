"""``report/grid.rrd``: every run's per-epoch curves in one rerun recording (docs/recording.md).

Entities ``runs/<env>/<algo>/s<seed>/<metric>`` for the metrics of :data:`METRICS`, on the
timelines ``env_steps`` and ``epoch``; the blueprint has one time-series view per env and
metric holding every algo's and seed's line, coloured by algo, so PPG, PPO and VPG overlay.
``ppg-viz replay GRID_DIR/report/grid.rrd`` opens it.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import rerun as rr
import rerun.blueprint as rrb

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


def entity_path(key: RunKey, metric: str) -> str:
    return f"runs/{key.env}/{key.algo}/s{key.seed}/{metric}"


def grid_blueprint(keys: list[RunKey]) -> rrb.Blueprint:
    """One view per env and metric, each holding every run of that env."""
    envs = sorted({key.env for key in keys})
    views = [
        rrb.TimeSeriesView(
            name=f"{env} {metric}",
            origin="/",
            contents=[entity_path(key, metric) for key in keys if key.env == env],
        )
        for env in envs
        for metric in METRICS
    ]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


def write_grid_recording(path: Path, progress: dict[RunKey, pd.DataFrame]) -> Path:
    """Write ``path`` from each run's progress.csv rows (runs with no rows are left out)."""
    keys = sorted(key for key, frame in progress.items() if not frame.empty)
    recording = rr.RecordingStream("ppg_viz", recording_id=f"grid-{path.parent.parent.name}")
    recording.save(str(path), default_blueprint=grid_blueprint(keys))
    recording.send_recording_name(f"grid {path.parent.parent.name}")
    for key in keys:
        frame = progress[key]
        indexes = [
            rr.TimeColumn("env_steps", sequence=frame["TotalEnvInteracts"].to_numpy()),
            rr.TimeColumn("epoch", sequence=frame["Epoch"].to_numpy()),
        ]
        colour = ALGO_COLOURS.get(key.algo, (120, 120, 120))
        for metric, column in METRICS.items():
            entity = entity_path(key, metric)
            recording.log(entity, rr.SeriesLines(colors=[colour], names=[f"{key.algo} s{key.seed}"]), static=True)
            recording.send_columns(
                entity, indexes=indexes, columns=rr.Scalars.columns(scalars=frame[column].to_numpy())
            )
    recording.flush()
    recording.disconnect()
    return path
