"""The grid's live view and GRID_DIR/grid.rrd: the progress tail, the plane file, and a tiny grid on
local Ray watched in Chromium (tests/conftest.py opens the page)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from ppg_viz.experiments.grid_live import ProgressTail

from .conftest import (
    PPG_VIZ,
    assert_curve_spans,
    chromium_page,
    class_coloured_pixels,
    colour_mask,
    free_ports,
    grid_curve_panel,
    needs_chromium,
    save_what_the_server_holds,
    screenshot,
    wait_until_drawn,
)
from .grid_folders import ENV, HEADER, grid_rrd_contents, one_running_run, progress_row


def epochs(rows: list) -> list[int]:
    return [row.epoch for row in rows]


def test_progress_tail_gives_whole_rows_once_and_in_order(tmp_path: Path) -> None:
    """A half-written last line waits for its end; a file cut back by a resumed run (replaced, or cut
    in place) gives only the epochs not given before."""
    path = tmp_path / "progress.csv"
    tail = ProgressTail(path)
    assert tail.new_rows() == []  # not written yet
    path.write_text(HEADER + progress_row(0) + progress_row(1) + progress_row(2)[:5])
    rows = tail.new_rows()
    assert epochs(rows) == [0, 1] and rows[1].values == {"return": 10.0, "entropy": 0.9, "kl": 0.01}
    assert rows[1].env_steps == 400
    with open(path, "a") as handle:
        handle.write(progress_row(2)[5:] + progress_row(3))
    assert epochs(tail.new_rows()) == [2, 3]
    assert tail.new_rows() == []
    # A retry resumes from the checkpoint of epoch 1: the file is replaced by a shorter one, then grows.
    replacement = tmp_path / "progress.csv.tmp"
    replacement.write_text(HEADER + progress_row(0) + progress_row(1))
    os.replace(replacement, path)
    assert tail.new_rows() == []
    with open(path, "a") as handle:
        handle.write(progress_row(2) + progress_row(3) + progress_row(4))
    assert epochs(tail.new_rows()) == [4]
    # Cut in place (a failed append cut back) and written again, longer than before.
    os.truncate(path, len(HEADER + progress_row(0)))
    with open(path, "a") as handle:
        handle.write(progress_row(1) + progress_row(2) + progress_row(3) + progress_row(4) + progress_row(5))
    assert epochs(tail.new_rows()) == [5]
    assert tail.last_epoch == 5 and tail.last_env_steps == 1200


def test_a_run_folder_becomes_curves_and_a_plane_in_grid_rrd(tmp_path: Path) -> None:
    """A real two-epoch run with the grid task's plane writer, then the driver's view of its folder
    (no Ray): every epoch once on both timelines, the plane classified by the run's own rule."""
    from ppg_core.config import TrainConfig
    from ppg_core.trainer import Trainer
    from ppg_viz.experiments.grid_live import GridView
    from ppg_viz.experiments.grid_plane import PLANE_FILE, PlaneFileWriter, read_plane_file
    from ppg_viz.experiments.manifest import GridSpec, Manifest, shared_train_fields

    grid_dir = tmp_path / "grid"
    flags = TrainConfig(steps_per_epoch=200, num_envs=1, epochs=2)
    spec = GridSpec((ENV,), ("ppg",), (1, 2), shared_train_fields(flags))
    key, queued = spec.run_keys()
    run_dir = key.run_dir(grid_dir)
    config = spec.config_for(key, run_dir, resume=False, execution={"num_workers": 1, "torch_threads": 1})
    Trainer(config, run_dir=run_dir, observers=[PlaneFileWriter(run_dir)]).run()
    plane = read_plane_file(run_dir / PLANE_FILE)
    assert plane is not None and (plane.epoch, plane.algo, plane.points_total) == (1, "ppg", 200)
    assert plane.advantages.shape == plane.log_ratio.shape == (200,) and plane.iteration > 0
    manifest = Manifest.new(spec)
    manifest.runs[key.name].state = "done"
    view = GridView(grid_dir, spec.run_keys())
    view.update(manifest, {key.name: 1})
    view.update(manifest, {key.name: 1})  # nothing new: nothing sent twice
    view.close()
    contents = grid_rrd_contents(grid_dir / "grid.rrd")
    root = f"runs/{ENV}/ppg/s1"
    for metric in ("return", "entropy", "kl"):
        assert [(row["epoch"], row["env_steps"]) for row in contents[f"{root}/{metric}"] if "value" in row] == [
            (0, 200),
            (1, 400),
        ]
    points = [row for row in contents[f"{root}/plane/points"] if "points" in row]
    assert len(points) == 1 and points[0]["points"] == 200 and (points[0]["epoch"], points[0]["env_steps"]) == (1, 400)
    assert points[0]["class_ids"] == {int(c) for c in plane.class_ids()}
    label = [row["label"] for row in contents[f"{root}/plane/label"] if "label" in row]
    assert label == [f"ppg s1: epoch 1, iteration {plane.iteration}"]
    assert {f"{root}/plane/clip/upper", f"{root}/plane/clip/lower"} <= set(contents)
    assert not any(name.startswith(f"runs/{ENV}/ppg/s2/") and "value" in row for name, r in contents.items() for row in r)
    status = contents["grid/status"][-1]["text"]
    assert f"| {key.name} | done | 1 | 2 |" in status and f"| {queued.name} | queued | 1 | 0 |" in status


# ---- a tiny grid on local Ray, watched in Chromium --------------------------------------------------

URL = re.compile(r"live view: (http://127\.0\.0\.1:\d+/\?url=\S+)")
STEPS_PER_EPOCH, EPOCHS = 1100, 3
"""Rows at 1,100, 2,200 and 3,300 env steps: a span past the 2,000 timeline units beyond which
rerun's own time axis shows only about 1,000 around the cursor."""


def colour_pixels(image: np.ndarray, colour: tuple[int, ...], tolerance: int = 12) -> int:
    return int(colour_mask(image, colour, tolerance).sum())


@needs_chromium
@pytest.mark.xdist_group("browser")
def test_a_tiny_grid_is_watched_live_in_chromium_and_grid_rrd_is_the_same(tmp_path: Path) -> None:
    """ppg x seeds 1, 2 and vpg x seed 1 train; vpg seed 2's folder is taken by a file, so it fails twice.
    The page draws every algo's curves, ppg's return from its first epoch to its latest, and a
    plane in the class colours; grid.rrd holds every run's epochs, a plane per run that trained,
    and says which run was retried and failed."""
    from ppg_core.plane import PointClass
    from ppg_viz.experiments.commands import GridCommand, RunFlags, grid_spec
    from ppg_viz.experiments.grid_plane import PLANE_POINTS
    from ppg_viz.experiments.grid_recording import ALGO_COLOURS
    from ppg_viz.experiments.manifest import Manifest
    from ppg_viz.palette import CLASS_COLOURS

    out = tmp_path / "grid"
    out.mkdir()
    flags = RunFlags(steps_per_epoch=STEPS_PER_EPOCH, num_envs=1, epochs=EPOCHS)
    Manifest.new(grid_spec(GridCommand(out=out, envs=(ENV,), algos=("ppg", "vpg"), seeds=("1-2",), train=flags))).save(out)
    blocked = out / "runs" / ENV / "vpg" / "s2"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("not a folder")
    grpc_port, web_port = free_ports(2)
    process = subprocess.Popen(
        [PPG_VIZ, "grid", "--out", str(out), "--envs", ENV, "--algos", "ppg", "vpg", "--seeds", "1-2",
         "--steps-per-epoch", str(STEPS_PER_EPOCH), "--num-envs", "1", "--epochs", str(EPOCHS), "--no-open",
         "--port", str(grpc_port), "--web-port", str(web_port), "--serve-secs", "240"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    printed: list[str] = []
    try:
        assert process.stdout is not None
        url = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = process.stdout.readline()
            assert line or process.poll() is None, "".join(printed)
            printed.append(line)
            match = URL.search(line)
            url = match.group(1) if match else None
        assert url is not None, "no live view address printed:\n" + "".join(printed)
        done_at: list[float] = []

        def drawn(image: np.ndarray) -> bool:
            """Every algo's curves and a plane drawn, a few seconds after ppg's last epochs are in:
            only then does the env_steps timeline span past 2,000."""
            rows = [run / "progress.csv" for run in (out / "runs" / ENV / "ppg").glob("s*")]
            if not done_at and all(path.exists() and len(path.read_text().splitlines()) > EPOCHS for path in rows):
                done_at.append(time.monotonic())
            curves, planes = image[:, : int(0.58 * image.shape[1])], image[:, int(0.62 * image.shape[1]) :]
            algos = {algo: colour_pixels(curves, ALGO_COLOURS[algo]) for algo in ("ppg", "vpg")}
            return (
                bool(done_at)
                and time.monotonic() - done_at[0] > 8
                and min(algos.values()) >= 30
                and class_coloured_pixels(planes) >= 100
            )

        with chromium_page(url) as page:
            # The grid trains meanwhile: the curves and planes come as epochs end.
            image = wait_until_drawn(page, drawn, timeout_secs=180)
            screenshot(page, "grid_live")
        curves, planes = image[:, : int(0.58 * image.shape[1])], image[:, int(0.62 * image.shape[1]) :]
        algos = {algo: colour_pixels(curves, ALGO_COLOURS[algo]) for algo in ("ppg", "vpg")}
        assert min(algos.values()) >= 30, f"pixels of each algo's curve colour: {algos}"
        # The timeline starts at env step 0, where the failed run's events are: the first rows (at
        # 1,100) a third of the way in; rerun's own axis would end at the panel's middle.
        assert_curve_spans(image, grid_curve_panel(image, 0), ALGO_COLOURS["ppg"], "ppg's return", starts_by=0.4)
        assert class_coloured_pixels(planes) >= 100, "the selected run's plane is not drawn in the class colours"
        quadrants = [colour_pixels(planes, CLASS_COLOURS[c]) for c in (PointClass.Q1, PointClass.Q3)]
        assert min(quadrants) > 0, f"Q1 and Q3 pixels in the plane: {quadrants}"
        process.send_signal(signal.SIGTERM)  # ends --serve-secs early: the grid itself must be done by now
        rest, _ = process.communicate(timeout=120)
        printed.append(rest)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    text = "".join(printed)
    assert process.returncode == 1, text  # one run failed
    assert "3 done, 1 failed" in text and f"ppg-viz replay {out / 'grid.rrd'}" in text
    contents = grid_rrd_contents(out / "grid.rrd")
    every_epoch = [(epoch, STEPS_PER_EPOCH * (epoch + 1)) for epoch in range(EPOCHS)]
    for name in (f"{ENV}/ppg/s1", f"{ENV}/ppg/s2", f"{ENV}/vpg/s1"):
        for metric in ("return", "entropy", "kl"):
            rows = [(row["epoch"], row["env_steps"]) for row in contents[f"runs/{name}/{metric}"] if "value" in row]
            assert rows == every_epoch, (name, metric, rows)
        planes_logged = [row for row in contents[f"runs/{name}/plane/points"] if "points" in row]
        assert planes_logged and planes_logged[-1]["epoch"] == EPOCHS - 1
        assert planes_logged[-1]["points"] == min(STEPS_PER_EPOCH, PLANE_POINTS)  # an even subsample
    failed = f"{ENV}/vpg/s2"
    assert not any("value" in row for row in contents.get(f"runs/{failed}/return", []))
    events = [row["text"] for row in contents["grid/events"]]
    assert any(re.match(rf"retry   {failed} \(attempt 2 of 2\) after: NotADirectoryError", e) for e in events), events
    assert any(re.match(rf"failed  {failed} after 2 attempts: NotADirectoryError", e) for e in events), events
    status = contents["grid/status"][-1]["text"]
    assert re.search(rf"\| {failed} \| failed \| 2 \| 0 \| failed: NotADirectoryError", status), status
    assert f"| {ENV}/ppg/s1 | done | 1 | {EPOCHS} |" in status


def test_the_grid_view_outlives_its_rerun_server(tmp_path: Path) -> None:
    """The live view's server is killed mid-grid: the next look restarts it on the same ports with
    grid.rrd so far, says so in grid/events, and goes on; the file never missed a row."""
    from ppg_viz.experiments.grid_live import GridView
    from ppg_viz.rerun.live import LiveView
    from ppg_viz.rerun.viewer import RerunWebViewer

    grid_dir, spec, key, progress, manifest = one_running_run(tmp_path)
    grpc_port, web_port = free_ports(2)
    live = LiveView(RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port), grid_dir / "grid.rrd")
    view = GridView(grid_dir, spec.run_keys(), live=live)
    try:
        view.update(manifest, {key.name: 1})
        first = live.viewer.process.pid
        os.killpg(first, signal.SIGKILL)  # the server and its guard shell, as a crash would
        live.viewer.process.wait()
        with open(progress, "a") as handle:
            handle.write(progress_row(1))
        # The next look sees the server gone (whether or not rerun's client has noticed) and restarts it.
        view.update(manifest, {key.name: 1})
        assert not view.failed and not live.lost
        assert live.viewer.process.pid != first and live.viewer.process.poll() is None
        with open(progress, "a") as handle:
            handle.write(progress_row(2))
        view.update(manifest, {key.name: 1})
        assert live.recoveries == 1 and live.viewer.process.poll() is None  # one restart, not a second
        assert (live.viewer.grpc_port, live.viewer.web_port) == (grpc_port, web_port)
    finally:
        view.close()
        live.stop()
    contents = grid_rrd_contents(grid_dir / "grid.rrd")
    assert [row["epoch"] for row in contents[f"runs/{ENV}/ppo/s1/return"] if "value" in row] == [0, 1, 2]
    assert any("[live_view_lost]" in row["text"] and "restarted it" in row["text"] for row in contents["grid/events"])


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # read while written, as a viewer would
def test_the_grid_s_live_view_gets_its_looks_at_most_every_live_every_secs_and_grid_rrd_every_look(
    tmp_path: Path,
) -> None:
    """Each arrival makes an open page redraw (in software, over a second of CPU), so the live
    stream holds what the 2 s looks find and sends it once per live_every_secs; grid.rrd is
    flushed at every look, and the view's end sends what is held. What the server holds is read
    back by a real client of it (``rerun --save FILE URL``)."""
    from ppg_viz.experiments.grid_live import GridView
    from ppg_viz.rerun.live import LiveView
    from ppg_viz.rerun.viewer import RerunWebViewer

    grid_dir, spec, key, progress, manifest = one_running_run(tmp_path)
    grpc_port, web_port = free_ports(2)
    live = LiveView(RerunWebViewer.start(grpc_port=grpc_port, web_port=web_port), grid_dir / "grid.rrd")
    view = GridView(grid_dir, spec.run_keys(), live=live, live_every_secs=3600.0)
    returns = lambda path: [row["epoch"] for row in grid_rrd_contents(path)[f"runs/{ENV}/ppo/s1/return"] if "value" in row]  # noqa: E731
    try:
        view.update(manifest, {key.name: 1})  # the first look goes at once
        assert view.live_recording is not None and view.live_recording.holds == 0
        for epoch in (1, 2):
            with open(progress, "a") as handle:
                handle.write(progress_row(epoch))
            view.update(manifest, {key.name: 1})
        assert view.live_recording.holds > 0, "looks within live_every_secs of the last arrival are held"
        assert returns(grid_dir / "grid.rrd") == [0, 1, 2], "grid.rrd has every look at once"
        view.close()
        assert view.live_recording is None
        saved = tmp_path / "server.rrd"
        client = save_what_the_server_holds(live.grpc_url, saved)
        try:
            deadline, seen = time.monotonic() + 60, []
            while seen != [0, 1, 2] and time.monotonic() < deadline:
                time.sleep(0.5)
                try:
                    seen = returns(saved)
                except (OSError, KeyError, ValueError):
                    continue
        finally:
            os.killpg(client.pid, signal.SIGKILL)
            client.wait()
        assert seen == [0, 1, 2], "the view's end sent what the live stream held"
    finally:
        view.close()
        live.stop()
