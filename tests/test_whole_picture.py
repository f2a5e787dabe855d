"""Every view opens on the whole picture: curves from a run's first point to its latest, nothing
drawn over the data, the robot filling its panel.

rerun's own time axis shows about 1,000 timeline units around the cursor once a timeline spans
more than 2,000, so the browser tests here record past that: 26 epochs of 81 snapshots, or
env_steps rows 4,000 apart. The live view of a grid is seen in tests/test_grid_live.py, the
replay of a run in tests/test_browser.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun as rr
import rerun.blueprint as rrb
import torch
from torch.distributions import Normal

from ppg_viz.experiments.grid_recording import ALGO_COLOURS, grid_blueprint, write_grid_recording
from ppg_viz.experiments.manifest import RunKey
from ppg_viz.palette import OBJECTIVE_COLOURS
from ppg_viz.rerun.blueprint import PLANE_SHARE, SIDE_ROWS, SIDE_SHARE, SMALL_PANELS, WHOLE_TIMELINE, blueprint
from ppg_viz.rerun.plane import LABEL_LINE_CHARS, LABEL_LINES, kept_elsewhere_label, label_text

from .conftest import (
    WHOLE_RUN,
    assert_curve_spans,
    chromium_page,
    class_coloured_pixels,
    curve_spans,
    grid_curve_panel,
    needs_chromium,
    port_flags,
    run_panel,
    screenshot,
    start_ppg_viz,
    stop_group,
    wait_until_drawn,
)
from .grid_folders import ENV, HEADER

RED = OBJECTIVE_COLOURS["all"]


def views(container: object) -> list[rrb.View]:
    """Every view of a blueprint's container, depth first."""
    found: list[rrb.View] = []
    for item in getattr(container, "contents", []):
        found += [item] if isinstance(item, rrb.View) else views(item)
    return found


def test_every_curve_panel_opens_on_the_whole_timeline_and_draws_no_legend() -> None:
    """A run's layout (the trainer's and a library's) and a grid's: every time-series view's x axis
    spans the whole timeline (it grows with a live run), and none draws a legend over its curves."""
    whole = rr.blueprint.components.TimeRangeBatch(WHOLE_TIMELINE).as_arrow_array()
    keys = [RunKey(ENV, algo, seed) for algo in ("ppg", "ppo") for seed in (1, 2)]
    layouts = {"run": blueprint(), "library run": blueprint(points="loss"), "TRL run": blueprint(points="tokens"), "grid": grid_blueprint(keys)}
    for layout, plan in layouts.items():
        curves = [view for view in views(plan.root_container) if isinstance(view, rrb.TimeSeriesView)]
        assert len(curves) >= 3, layout
        for view in curves:
            axis, legend = view.properties["TimeAxis"], view.properties["PlotLegend"]
            assert axis.view_range.as_arrow_array().equals(whole), (layout, view.name)
            assert legend.visible.as_arrow_array().to_pylist() == [False], (layout, view.name)


TITLE_CHARACTER_PX, TITLE_ICONS_PX = 6.2, 100
"""rerun's view titles: about 6 pixels a character (5.95 measured), and the view's icon and its
help, visibility and maximise buttons."""


def test_every_run_panels_name_fits_its_title_bar_at_1280x800() -> None:
    """With the blueprint and selection panels shut, at 1280 pixels: each panel's name, which says
    what it shows and which line is which colour, fits its title bar."""
    width = 1280
    side = width * SIDE_SHARE / (PLANE_SHARE + SIDE_SHARE)
    for points in ("iteration", "loss", "tokens"):  # the trainer's, a library loop's, TRL's
        plan = blueprint(points=points)
        (plane_tabs, side_column) = plan.root_container.contents
        room = {str(view.name): width - side for view in views(plane_tabs)}
        rows = dict(zip(SIDE_ROWS, side_column.contents, strict=True))
        room |= {str(view.name): side for name in ("objective", "kl", "counts") for view in views(rows[name])}
        shares = sum(SMALL_PANELS.values())
        for view, share in zip(views(rows["small"]), SMALL_PANELS.values(), strict=True):
            room[str(view.name)] = side * share / shares
        for name, pixels in room.items():
            tabs = len(views(plane_tabs)) if name in [str(view.name) for view in views(plane_tabs)] else 1
            needed = (len(name) * TITLE_CHARACTER_PX + TITLE_ICONS_PX / 2) * tabs + TITLE_ICONS_PX / 2
            assert needed <= pixels, f"{name!r} needs {needed:.0f} of its {pixels:.0f} pixels"
        for view in views(rows["tabs"]):
            assert len(str(view.name)) <= 20, f"tab {view.name!r}"


@pytest.mark.parametrize(
    "text",
    [
        "epoch 3, iteration 12",
        "roll-out 12, after 640 steps: the whole roll-out re-evaluated (1000 of 4000 points)",
        "ppg s1: epoch 1, iteration 80 (200 of 4000 points); failed: NotADirectoryError: [Errno 20] Not a "
        "directory: '/very/long/path/to/a/grid/folder/runs/HopperBulletEnv-v0/ppg/s1'",
        "x" * 200,
    ],
)
def test_the_plane_label_fits_its_panel_whatever_it_says(text: str) -> None:
    lines = label_text(text).splitlines()
    assert 1 <= len(lines) <= LABEL_LINES and all(len(line) <= LABEL_LINE_CHARS for line in lines), lines
    if len(text) <= LABEL_LINE_CHARS:
        assert lines == [text]


def test_the_kept_elsewhere_label_says_whose_points_in_two_whole_lines() -> None:
    from ppg_core.settings import KeepSchedule

    kept = KeepSchedule(first_epochs=3, every_epochs=50)
    for epoch, shown in ((3, 2), (49, 2), (51, 50), (12345, 12300)):
        text = label_text(kept_elsewhere_label(epoch, kept))
        assert "..." not in text and text.splitlines()[1].startswith(f"the points are epoch {shown}'s"), text


# ---- the robot's camera ---------------------------------------------------------------------


def test_robot_bounds_reach_each_shapes_far_side() -> None:
    """A capsule along z at the origin and a box turned 90 degrees about z at x = 2: the bounds
    are their extents, exactly."""
    from ppg_core.sim import Shape, robot_bounds

    quarter_turn = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))
    capsule = Shape(0, "capsule", (0.1, 0.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (1, 1, 1, 1), "leg")
    box = Shape(1, "box", (0.3, 0.1, 0.2), (0.0, 0.0, 0.0), quarter_turn, (1, 1, 1, 1), "torso")
    poses = np.array([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0], [2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    low, high = robot_bounds([capsule, box], poses)
    np.testing.assert_allclose(low, [-0.1, -0.3, 0.4], atol=1e-12)
    np.testing.assert_allclose(high, [2.1, 0.3, 1.6], atol=1e-12)


def robot_box(frame: np.ndarray) -> tuple[float, float, float, float]:
    """(height, width, centre x, centre y) of the robot's coloured parts, as fractions of the frame:
    saturated pixels, where the floors (pale blue and white; grey-green) and the sky are not."""
    spread = frame.max(axis=-1).astype(np.int16) - frame.min(axis=-1)
    ys, xs = np.nonzero((spread > 75) & (frame.min(axis=-1) < 130))
    height, width = frame.shape[:2]
    if xs.size == 0:
        return 0.0, 0.0, 0.5, 0.5
    return (
        (ys.max() - ys.min() + 1) / height,
        (xs.max() - xs.min() + 1) / width,
        (xs.max() + xs.min()) / 2 / width,
        (ys.max() + ys.min()) / 2 / height,
    )


@pytest.mark.parametrize(
    "env_id", ["HopperBulletEnv-v0", "Walker2DBulletEnv-v0", "AntBulletEnv-v0", "HalfCheetahBulletEnv-v0", "Hopper-v5"]
)
def test_the_robot_camera_frames_the_robot_and_follows_its_torso(env_id: str) -> None:
    """In a fresh process per env (MuJoCo's EGL contexts do not outlive a closed env well): the
    robot spans at least 60% of the frame's height or width at its start, and after 150 steps of
    random actions (a Hopper has fallen by then, a HalfCheetah moved) it is still in the frame's
    middle, at least a fifth of it (a fallen Walker2D folds up)."""
    script = f"""
import json, os, sys
os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np
from ppg_core.envs import quiet_native_output
from ppg_core.sim import probe_for
from ppg_viz.robot import RobotCamera, _make_render_env
env = _make_render_env({env_id!r}, 240, 180, 1000)
with quiet_native_output():
    env.reset(seed=0)
camera = RobotCamera(env, probe_for(env))
rng = np.random.default_rng(0)
frames = [camera.render()]
for _ in range(150):
    env.step(rng.uniform(-1, 1, env.action_space.shape))
frames.append(camera.render())
np.save(sys.argv[1], np.stack(frames))
"""
    out = Path(os.environ.get("TMPDIR", "/tmp")) / f"frames-{env_id}-{os.getpid()}.npy"
    done = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    try:
        frames = np.load(out)
    finally:
        out.unlink(missing_ok=True)
    for moment, frame, fill in zip(("at the start", "after 150 steps"), frames, (0.6, 0.2), strict=True):
        height, width, x, y = robot_box(frame)
        assert max(height, width) >= fill, f"{env_id} {moment}: the robot spans {height:.0%} x {width:.0%}"
        assert 0.25 <= x <= 0.75 and 0.2 <= y <= 0.8, f"{env_id} {moment}: the robot's centre at ({x:.2f}, {y:.2f})"


# ---- in Chromium ----------------------------------------------------------------------------


@pytest.mark.slow  # 1-2 minutes: a run trains while Chromium draws it in software
@needs_chromium
@pytest.mark.xdist_group("browser")
def test_the_live_view_opens_on_the_whole_run_and_follows_it_in_chromium(tmp_path: Path) -> None:
    """A run past 2,000 snapshots, watched live: the objective's curve runs from the first snapshot
    to the latest, and still does ten seconds on, the run having grown meanwhile."""
    run_dir = tmp_path / "run"
    long_run = [*WHOLE_RUN[2:], "--epochs", "1000"]  # some 4 minutes: it trains on while the page is open
    process, url = start_ppg_viz(
        "train", "--env", "InvertedPendulumBulletEnv-v0", *long_run, "--no-open", "--no-control-room", "--no-robot",
        "--out", str(run_dir), *port_flags("--port", "--web-port"),
    )  # fmt: skip
    progress = run_dir / "progress.csv"

    def rows() -> int:
        return len(progress.read_text().splitlines()) if progress.exists() else 0

    try:
        deadline = time.monotonic() + 120
        while rows() <= 27 and time.monotonic() < deadline:
            time.sleep(1)
        assert rows() > 27, "the run did not reach 26 epochs"
        with chromium_page(url) as page:
            objective = run_panel(np.zeros((900, 1600, 3)), "objective")
            first = wait_until_drawn(
                page,
                lambda image: class_coloured_pixels(image) >= 200 and curve_spans(objective, RED)(image),
                timeout_secs=120,
            )
            screenshot(page, "live_view_whole")
            epochs_then = rows()
            page.wait_for_timeout(10_000)
            later = screenshot(page, "live_view_whole_later")
        assert process.poll() is None, "the run ended before the page was seen"
        assert rows() > epochs_then, "the run did not grow while the page was open"
    finally:
        stop_group(process)
    assert_curve_spans(first, objective, RED, "L, live")
    assert_curve_spans(later, objective, RED, "L, live, ten seconds on")


def library_run(run_dir: Path) -> None:
    """A library's loop (ppg_viz.PlaneLogger) past 2,000 snapshots: a snapshot after every step,
    70 roll-outs of 96 samples, 10 passes of 3 minibatches."""
    import ppg_viz

    samples, minibatch = 96, 32
    plane = ppg_viz.PlaneLogger(run_dir, points="rollout", every="step")
    generator = torch.Generator().manual_seed(0)
    mean = torch.zeros(samples, 2, requires_grad=True)
    optimizer = torch.optim.SGD([mean], lr=0.05)
    for _ in range(70):
        with torch.no_grad():
            old = Normal(mean.detach().clone(), torch.ones(samples, 2))
            actions = old.loc + torch.randn(samples, 2, generator=generator)
            log_prob_old = old.log_prob(actions).sum(1)
        advantages = torch.randn(samples, generator=generator)
        plane.rollout(
            advantages=advantages,
            log_prob_old=log_prob_old,
            evaluate=lambda actions=actions: (Normal(mean, torch.ones(samples, 2)).log_prob(actions).sum(1), None),
        )
        for _ in range(10):
            for indices in torch.randperm(samples, generator=generator).split(minibatch):
                log_prob = Normal(mean[indices], torch.ones(len(indices), 2)).log_prob(actions[indices]).sum(1)
                plane.step(indices=indices, advantages=advantages[indices], log_prob=log_prob)
                loss = -(torch.exp(log_prob - log_prob_old[indices]) * advantages[indices]).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
    plane.close()


def write_grid_folder(grid_dir: Path, keys: list[RunKey], epochs: int) -> None:
    """GRID_DIR/grid.rrd as the grid's view writes it from its runs' progress.csv (no Ray, no
    training): ``epochs`` rows a run, 4,000 env steps apart."""
    from ppg_core.config import TrainConfig
    from ppg_viz.experiments.grid_live import GridView
    from ppg_viz.experiments.manifest import GridSpec, Manifest, shared_train_fields

    spec = GridSpec((ENV,), tuple(sorted({key.algo for key in keys})), (1,), shared_train_fields(TrainConfig()))
    manifest = Manifest.new(spec)
    for key in spec.run_keys():
        key.run_dir(grid_dir).mkdir(parents=True)
        rows = [
            f"{e},{10.0 * e + (20 if key.algo == 'ppg' else 0)},{4000 * (e + 1)},{0.9 - 0.01 * e},0.01\n"
            for e in range(epochs)
        ]
        (key.run_dir(grid_dir) / "progress.csv").write_text(HEADER + "".join(rows))
        manifest.runs[key.name].state = "done"
    view = GridView(grid_dir, spec.run_keys())
    view.update(manifest, {key.name: epochs - 1 for key in spec.run_keys()})
    view.close()


def progress_frames(keys: list[RunKey], epochs: int) -> dict[RunKey, pd.DataFrame]:
    """progress.csv rows as the report reads them: ``epochs`` a run, 4,000 env steps apart."""
    epoch = np.arange(epochs)
    return {
        key: pd.DataFrame({
            "Epoch": epoch,
            "TotalEnvInteracts": 4000 * (epoch + 1),
            "AverageEpRet": 10.0 * epoch + (20 if key.algo == "ppg" else 0),
            "Entropy": 0.9 - 0.01 * epoch,
            "KL": np.full(epochs, 0.01),
        })
        for key in keys
    }  # fmt: skip


@pytest.mark.slow  # about 2 minutes: four files, each opened in Chromium
@needs_chromium
@pytest.mark.xdist_group("browser")
def test_saved_views_open_on_the_whole_run_in_chromium(tmp_path: Path) -> None:
    """A library run's run.rrd, GRID_DIR/grid.rrd, the report's grid.rrd and a run's eval.rrd, each
    replayed: the curves from the first point to the last, and in eval.rrd the robot (a Hopper)
    filling its panel."""
    from ppg_core.config import TrainConfig
    from ppg_core.trainer import Trainer
    from ppg_viz.experiments.eval import evaluate_run

    library_run(tmp_path / "library")
    keys = [RunKey(ENV, algo, 1) for algo in ("ppg", "ppo")]
    write_grid_folder(tmp_path / "grid", keys, epochs=10)
    (tmp_path / "report").mkdir()
    write_grid_recording(tmp_path / "report" / "grid.rrd", progress_frames(keys, epochs=10))
    hopper = tmp_path / "hopper"
    Trainer(TrainConfig(env=ENV, epochs=1, steps_per_epoch=200, num_envs=1, robot_every=0), run_dir=hopper).run()
    evaluate_run(hopper, episodes=1, seed=0, record=1)

    def replayed(path: Path, name: str, drawn):  # type: ignore[no-untyped-def]
        process, url = start_ppg_viz("replay", str(path), "--no-open", *port_flags("--port", "--web-port"))
        try:
            with chromium_page(url) as page:
                image = wait_until_drawn(page, drawn, timeout_secs=120)
                screenshot(page, name)
                return image
        finally:
            stop_group(process)

    objective = run_panel(np.zeros((900, 1600, 3)), "objective")
    image = replayed(tmp_path / "library" / "run.rrd", "library_replay", curve_spans(objective, RED))
    assert_curve_spans(image, objective, RED, "a library run's L")
    returns = grid_curve_panel(np.zeros((900, 1600, 3)), 0)
    for path, name in (
        (tmp_path / "grid" / "grid.rrd", "grid_rrd"),
        (tmp_path / "report" / "grid.rrd", "report_grid_rrd"),
    ):
        image = replayed(path, name, curve_spans(returns, ALGO_COLOURS["ppg"]))
        assert_curve_spans(image, returns, ALGO_COLOURS["ppg"], f"{name}: ppg's return")
        assert_curve_spans(image, returns, ALGO_COLOURS["ppo"], f"{name}: ppo's return")
    # eval.rrd: one view per mode side by side, each as tall as the page below the top bar.
    left = (slice(60, 871), slice(0, 800))
    image = replayed(hopper / "eval.rrd", "eval_rrd", lambda image: robot_box(image[left])[0] >= 0.35)
    height, _, x, _ = robot_box(image[left])
    assert height >= 0.35, f"the Hopper spans {height:.0%} of its panel's height"
    assert 0.3 <= x <= 0.7, f"the Hopper's centre at {x:.2f} of its panel's width"
