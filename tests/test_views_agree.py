"""rerun's recording and the viser control room tell the same story about the same snapshot:
the same class names and colours, the same points in each class, the same counts."""

from __future__ import annotations

import numpy as np
import pytest

from ppg_core.config import TrainConfig
from ppg_core.control import Control
from ppg_core.plane import PointClass
from ppg_core.settings import KeepSchedule
from ppg_core.trainer import Trainer
from ppg_viz.palette import CLASS_COLOURS
from ppg_viz.rerun.recorder import PlaneBudget, RerunRecorder
from ppg_viz.rerun.rrd import read_run
from ppg_viz.viser.control_room import ControlRoom
from ppg_viz.viser.plane_plot import css

from .conftest import Recorder, free_port


@pytest.fixture(scope="module")
def both_views(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("agree") / "run"
    recorder = RerunRecorder(run_dir / "run.rrd", budget=PlaneBudget(KeepSchedule(first_epochs=2, every_epochs=1)))
    seen = Recorder()
    room = ControlRoom(Control(), port=free_port())
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=2, steps_per_epoch=400, num_envs=2,
                         max_iterations=10, value_iterations=2, upper=0.05, lower=-0.05)  # fmt: skip
    try:
        Trainer(config, run_dir=run_dir, observers=[seen, room, recorder]).run()
        room.stop_refresh()  # from here on only the test draws: the live refresh would show the newest snapshot
        yield run_dir, seen, room
    finally:
        room.stop()


def test_same_class_names_and_colours(both_views) -> None:
    from rerun.chunk import RrdReader

    run_dir, _, room = both_views
    described = {}
    for chunk in RrdReader(str(run_dir / "run.rrd")).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path.lstrip("/") == "plane" and "AnnotationContext:context" in batch.schema.names:
            for entry in batch.column("AnnotationContext:context").to_pylist()[0][0]:
                info = entry["class_description"]["info"]
                packed = info["color"]
                described[info["id"]] = (info["label"], tuple((packed >> shift) & 255 for shift in (24, 16, 8, 0)))
    # The control room draws the trainer's runs: the classes of a rule's two lines (no Q2 clipped).
    series = room.plane.series[1 : 1 + len(PointClass.OF_A_RULE)]
    for class_id, style in zip(PointClass.OF_A_RULE, series, strict=True):
        label, colour = described[class_id]
        assert style["label"] == label == PointClass.NAMES[class_id]
        assert colour == CLASS_COLOURS[class_id] and style["stroke"] == css(colour)


@pytest.mark.parametrize("which", ["first", "last"])
def test_same_points_in_each_class_and_same_counts(both_views, which: str) -> None:
    run_dir, seen, room = both_views
    run = read_run(run_dir / "run.rrd")
    record = [r for r in seen.iterations if r.epoch == 1][0 if which == "first" else -1]
    row = run.points[run.points["update"] == record.update].iloc[0]
    room.show_record(record)
    shown = room.plane.data
    x = shown[0]
    for column, class_id in enumerate(PointClass.OF_A_RULE, start=1):
        in_class = np.isfinite(shown[column])
        recorded = row["class_id"] == class_id
        viser_points = sorted(zip(x[in_class].round(6), shown[column][in_class].round(6), strict=True))
        rerun_points = sorted(zip(row["advantage"][recorded].astype(np.float64).round(6),
                                  row["log_ratio"][recorded].astype(np.float64).round(6), strict=True))  # fmt: skip
        assert viser_points == rerun_points, PointClass.NAMES[class_id]
    if which == "last":
        assert (row["class_id"] == PointClass.Q1_CLIPPED).sum() > 0, "the tight bounds clip: the test can fail"
    table = room.counts.content.split("\n")[2].strip("| ").split(" | ")
    paths = [
        "counts/q1",
        "counts/q2",
        "counts/q3",
        "counts/q4",
        "counts/axis",
        "counts/clip_upper",
        "counts/clip_lower",
    ]
    for path, text in zip(paths, table, strict=True):
        values = run.scalar(path)
        assert int(text) == int(values[values["update"] == record.update]["value"].iloc[0]), path
