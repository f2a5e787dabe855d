"""The run.rrd contract (recording.md), read back with rerun's own reader from a short real run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from ppg_core.config import TrainConfig
from ppg_core.control import Control
from ppg_core.plane import classify_points, ppo_clip_lines
from ppg_core.records import QueuedObserver
from ppg_core.settings import KeepSchedule
from ppg_core.trainer import Trainer
from ppg_viz.rerun.live import HeldStream
from ppg_viz.rerun.recorder import SCHEMA_VERSION, PlaneBudget, RerunRecorder
from ppg_viz.rerun.rrd import check_rrd, read_run
from ppg_viz.robot import RobotRenderer

from .conftest import Recorder, port_flags

N = 400
REQUIRED = [
    "run/config", "run/events", "plane", "plane/points", "plane/clip/upper", "plane/clip/lower",
    "objective/pos", "objective/neg", "objective/all",
    "kl/k1", "kl/k3", "kl/mean_d", "kl/exact", "kl/exact_reverse", "entropy",
    "counts/q1", "counts/q2", "counts/q3", "counts/q4", "counts/axis", "counts/clip_upper", "counts/clip_lower",
    "epoch/return/mean", "epoch/return/min", "epoch/return/max", "epoch/length",
    "epoch/stop_iteration", "epoch/value_loss", "epoch/explained_variance", "epoch/policy_std", "epoch/steps_per_second",
    "robot/camera",
]  # fmt: skip


@pytest.fixture(scope="module", params=["ppg", "ppo"])
def short_run(request, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp(request.param) / "run"
    recorder = RerunRecorder(run_dir / "run.rrd", budget=PlaneBudget(KeepSchedule(first_epochs=2, every_epochs=2)))
    renderer = RobotRenderer(recorder.log_frame, every_epochs=1, frames=5)
    seen = Recorder()
    config = TrainConfig(
        env="HopperBulletEnv-v0",
        algo=request.param,
        epochs=3,
        steps_per_epoch=N,
        num_envs=2,
        max_iterations=12,
        value_iterations=3,
        robot_every=1,
        robot_frames=5,
    )

    class WaitForClips(Recorder):
        def on_epoch(self, record) -> None:
            renderer.wait_idle(60)  # the test wants every clip; a real run never waits

    Trainer(config, run_dir=run_dir, observers=[seen, renderer, WaitForClips(), QueuedObserver(recorder)]).run()
    return request.param, run_dir, seen


def chunks_by_path(path: Path):
    found: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        found.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk.to_record_batch())
    return found


def test_every_required_path_and_timeline(short_run) -> None:
    algo, run_dir, _ = short_run
    found = chunks_by_path(run_dir / "run.rrd")
    for path in REQUIRED:
        assert path in found, path
    point_columns = set(found["plane/points"][0].schema.names)
    assert {"update", "epoch", "iteration", "env_steps"} <= point_columns
    # Schema 4: d is stored once, as the position's y; r = exp(d) is the reader's (8 bytes a point less).
    assert not {"log_ratio", "ratio"} & point_columns
    assert "frame" in set(found["robot/camera"][0].schema.names)
    config_text = str(found["run/config"][0].column("TextDocument:text").to_pylist())
    assert f"schema version: **{SCHEMA_VERSION}**" in config_text and "HopperBulletEnv-v0" in config_text
    assert any("AnnotationContext:context" in batch.schema.names for batch in found["plane"])
    assert any(f"reference/{'ppo' if algo == 'ppg' else 'ppg'}/upper" in path for path in found)


def test_snapshots_points_counts_and_classes(short_run) -> None:
    algo, run_dir, seen = short_run
    run = read_run(run_dir / "run.rrd")
    # Budget: epochs 0 and 1 (first two) and 2 (every second) keep their clouds.
    assert sorted(run.points["update"]) == [record.update for record in seen.iterations]
    for _, row in run.points.iterrows():
        assert row["advantage"].shape == (N,) and row["log_ratio"].shape == (N,) and row["class_id"].shape == (N,)
        if row["iteration"] == 0:
            assert np.all(row["log_ratio"] == 0.0)
        upper, lower = (0.2, -0.2) if algo == "ppg" else ppo_clip_lines(0.2)
        expected = classify_points(row["advantage"], row["log_ratio"], upper_line=upper, lower_line=lower)
        np.testing.assert_array_equal(row["class_id"], expected)
        np.testing.assert_allclose(row["ratio"], np.exp(row["log_ratio"]), rtol=1e-6)
    scalars = run.scalars
    counts = scalars[scalars["path"].str.startswith("counts/q") | (scalars["path"] == "counts/axis")]
    totals = counts.groupby("update")["value"].sum()
    assert len(totals) == len(seen.iterations) and np.all(totals == N)
    k1 = run.scalar("kl/k1")
    np.testing.assert_allclose(k1["value"], [record.stats.kl_k1 for record in seen.iterations], rtol=1e-6, atol=1e-9)
    assert list(k1["update"]) == sorted(k1["update"]), "the update timeline is strictly increasing"


def test_killed_run_leaves_a_file_that_replays_to_its_last_epoch(tmp_path: Path) -> None:
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "ppg_viz.cli", "train", "--env", "InvertedPendulumBulletEnv-v0", "--steps-per-epoch", "400",
         "--num-envs", "2", "--max-iterations", "5", "--value-iterations", "3", "--epochs", "500", "--no-viewer",
         "--no-robot", "--out", str(out), *port_flags("--control-port")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    progress = out / "progress.csv"
    deadline = time.monotonic() + 120
    while not (progress.exists() and len(progress.read_text().splitlines()) >= 4):
        assert time.monotonic() < deadline and process.poll() is None
        time.sleep(0.05)
    time.sleep(0.3)  # kill in the middle of an epoch, not at its boundary (the claim holds either way)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    epochs_done = len(progress.read_text().splitlines()) - 1
    check = check_rrd(out / "run.rrd")
    run = read_run(out / "run.rrd")
    returns = run.scalar("epoch/return/mean")
    assert check.messages > 0
    assert returns["epoch"].max() >= epochs_done - 2, "at most the epoch in flight is lost (flushed every epoch)"


def test_the_live_view_gets_every_epochs_cloud_and_the_plane_says_which(tmp_path: Path) -> None:
    """run.rrd keeps epoch 0's cloud only; the live stream (here a second file) gets every
    snapshot of epochs 1 and 2 too, subsampled, labelled with epoch, iteration and how many
    points; replay at epochs 1 and 2 says that the cloud it draws is an earlier epoch's."""
    from ppg_viz.rerun.recorder import LIVE_POINTS

    run_dir, live_file = tmp_path / "run", tmp_path / "live.rrd"
    recorder = RerunRecorder(
        run_dir / "run.rrd", budget=PlaneBudget(KeepSchedule(first_epochs=1, every_epochs=50)),
        live_sink=lambda: rr.FileSink(str(live_file)),
    )  # fmt: skip
    seen = Recorder()
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=3, steps_per_epoch=1200, num_envs=2,
                         max_iterations=4, value_iterations=2, robot_every=0)  # fmt: skip
    Trainer(config, run_dir=run_dir, observers=[seen, QueuedObserver(recorder)]).run()
    live, kept = read_run(live_file), read_run(run_dir / "run.rrd")
    assert sorted(kept.points["epoch"].unique()) == [0]
    assert sorted(live.points["update"]) == [record.update for record in seen.iterations], "every snapshot, live"
    sizes = {epoch: {row["log_ratio"].size for _, row in group.iterrows()} for epoch, group in live.points.groupby("epoch")}
    assert sizes == {0: {1200}, 1: {LIVE_POINTS}, 2: {LIVE_POINTS}}
    labels = label_texts(live_file)
    assert "epoch 0, iteration 3" in labels and f"epoch 2, iteration 3 ({LIVE_POINTS} of 1200 points)" in labels
    replayed = label_texts(run_dir / "run.rrd")
    assert "epoch 0, iteration 0" in replayed
    assert any(text.startswith("epoch 2: run.rrd keeps no cloud of it") for text in replayed), replayed


def label_texts(path: Path) -> list[str]:
    texts = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") == "plane/label":
            texts += [row[0] for row in chunk.to_record_batch().column("Points2D:labels").to_pylist() if row]
    return texts


def test_the_live_stream_sends_what_it_holds_at_once_each_call_at_its_own_threads_time(tmp_path: Path) -> None:
    """The live view's stream (HeldStream) sends nothing until it is released (an open page
    redraws once per arrival), then every call in order: each ``log`` at the time its own
    thread had set, as rerun itself would have sent it, and ``send_columns`` at its own times."""
    path = tmp_path / "live.rrd"
    stream = rr.RecordingStream("ppg_viz_test", recording_id="held")
    stream.set_sinks(rr.FileSink(str(path)))
    held = HeldStream(stream)
    held.set_time("update", sequence=7)

    def robot_thread() -> None:  # the robot renderer logs its frames from a thread of its own
        held.set_time("update", sequence=100)
        held.set_time("frame", sequence=3)
        held.log("robot/value", rr.Scalars([3.0]))

    thread = threading.Thread(target=robot_thread)
    thread.start()
    thread.join()
    held.log("entropy", rr.Scalars([1.5]))
    held.send_columns(
        "kl/k1", indexes=[rr.TimeColumn("update", sequence=[8, 9])], columns=rr.Scalars.columns(scalars=[0.1, 0.2])
    )
    stream.flush()
    assert held.holds == 3
    assert scalar_rows(path) == {}, "nothing reaches the sink before the release"
    held.flush(timeout_sec=10)
    assert held.holds == 0
    assert scalar_rows(path) == {
        "robot/value": [(100, 3, 3.0)],
        "entropy": [(7, None, 1.5)],
        "kl/k1": [(8, None, 0.1), (9, None, 0.2)],
    }


def scalar_rows(path: Path) -> dict[str, list[tuple[int | None, int | None, float]]]:
    """Each scalar entity's rows in a file: (update, frame, value)."""
    rows: dict[str, list[tuple[int | None, int | None, float]]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file still open has no footer
        chunks = list(RrdReader(str(path)).stream())
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        names = batch.schema.names
        updates, frames, values = (
            batch.column(name).to_pylist() if name in names else [None] * batch.num_rows
            for name in ("update", "frame", "Scalars:scalars")
        )
        for update, frame, value in zip(updates, frames, values, strict=True):
            rows.setdefault(chunk.entity_path.lstrip("/"), []).append((update, frame, round(value[0], 6)))
    return rows


def test_a_paused_run_s_step_reaches_the_live_view(tmp_path: Path) -> None:
    """The live stream goes out once an epoch; a run paused mid-epoch sends what it holds once it
    has been quiet a while (QueuedObserver's ``on_idle``), so the view shows the stepped snapshot."""
    run_dir, live_file = tmp_path / "run", tmp_path / "live.rrd"
    recorder = RerunRecorder(run_dir / "run.rrd", live_sink=lambda: rr.FileSink(str(live_file)))
    seen, control = Recorder(), Control(paused=True)
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=2, steps_per_epoch=200, num_envs=2,
                         num_workers=1, max_iterations=6, value_iterations=2, robot_every=0)  # fmt: skip
    trainer = Trainer(config, run_dir=run_dir, observers=[seen, QueuedObserver(recorder, idle_secs=0.5)], control=control)
    thread = threading.Thread(target=trainer.run)
    thread.start()
    try:
        control.step_iteration()  # the roll-out and snapshot 0, then paused again
        deadline = time.monotonic() + 120
        while not seen.iterations and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [record.iteration for record in seen.iterations] == [0]
        control.step_iteration()
        while len(seen.iterations) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        stepped = seen.iterations[-1]
        assert (stepped.epoch, stepped.iteration) == (0, 1)
        live_updates: list[int] = []
        while stepped.update not in live_updates and time.monotonic() < deadline:
            time.sleep(0.5)
            points = read_run(live_file).points if live_file.exists() else None
            live_updates = [int(update) for update in points["update"]] if points is not None and len(points) else []
        assert stepped.update in live_updates, "the paused run's last snapshot never reached the live view"
    finally:
        control.stop()
        thread.join(timeout=120)
    assert not thread.is_alive()
