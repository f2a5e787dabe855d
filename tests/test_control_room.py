"""The viser control room without a browser: its port, its refusals, its plane data."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from ppg_core.config import TrainConfig
from ppg_core.control import Control
from ppg_core.plane import PointClass
from ppg_viz.serving import port_is_free, wait_for_port_free
from ppg_viz.viser.control_room import ControlRoom, record_lines
from ppg_viz.viser.plane_plot import plane_columns

from .conftest import Recorder, free_port


def test_starts_on_a_free_port_and_frees_it_on_stop() -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        taken = blocker.getsockname()[1]
        room = ControlRoom(Control(), port=taken)
        try:
            assert room.port != taken and not port_is_free("127.0.0.1", room.port)
            assert room.url == f"http://127.0.0.1:{room.port}/"
        finally:
            room.stop()
        assert wait_for_port_free("127.0.0.1", room.port)


def test_a_port_taken_after_it_was_found_free_gives_the_port_viser_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two ppg-viz started at once find the same port free; viser, losing the race, binds the
    next one itself, and the room's address is that one (before: the other program's)."""
    from ppg_viz.viser import pages

    with socket.socket() as racer:
        racer.bind(("127.0.0.1", 0))
        racer.listen()
        taken = racer.getsockname()[1]
        monkeypatch.setattr(pages, "next_free_port", lambda host, start: taken)  # checked before the racer bound it
        room = ControlRoom(Control(), port=taken)
        try:
            assert room.port > taken and not port_is_free("127.0.0.1", room.port)
            assert room.url == f"http://127.0.0.1:{room.port}/"
        finally:
            room.stop()


def test_bad_values_are_refused_with_a_message_and_never_queued() -> None:
    control = Control()
    control.attach(TrainConfig().settings)
    room = ControlRoom(control, port=free_port())
    try:
        # Numeric inputs: what a browser sends is a number, NaN included; the validator words each refusal.
        cases = [("upper", -0.1, "u_b (--upper) must be > 0"), ("lower", 0.3, "l_b (--lower) must be < 0"),
                 ("target_kl", 0.0, "target KL"), ("upper", math.nan, "got nan"),
                 ("pi_lr", 5.0, "pi_lr (--pi-lr) must be in (0, 1]"), ("max_iterations", 2.5, "must be an integer >= 1")]  # fmt: skip
        for name, value, fragment in cases:
            good = room.form.inputs[name].value
            room.form.inputs[name].value = value
            assert room.apply_settings() is False
            assert "refused, nothing changed" in room.message.content and fragment in room.message.content
            room.form.inputs[name].value = good
        assert control.take_settings(TrainConfig().settings) is None, "nothing was queued"
        room.form.inputs["upper"].value = 0.3
        assert room.apply_settings() is True
        applied = control.take_settings(TrainConfig().settings)
        assert applied is not None and applied.upper == 0.3
    finally:
        room.stop()


def test_plane_series_match_the_classes_of_the_recording(tmp_path) -> None:
    from ppg_core.trainer import Trainer

    recorder = Recorder()
    config = TrainConfig(
        env="InvertedPendulumBulletEnv-v0", epochs=1, steps_per_epoch=400, num_envs=2, num_workers=1, max_iterations=8
    )
    Trainer(config, run_dir=tmp_path / "run", observers=[recorder]).run()
    record = recorder.iterations[-1]
    data = plane_columns(record.advantages, record.log_ratio, record_lines(record, "ppg"))
    class_ids = list(PointClass.OF_A_RULE)
    x = data[0]
    assert np.all(np.diff(x) >= 0), "uPlot needs x ascending"
    counts = record.stats.counts
    by_class = {class_id: int(np.isfinite(column).sum()) for class_id, column in zip(class_ids, data[1:8], strict=True)}
    assert by_class[PointClass.Q1] + by_class[PointClass.Q1_CLIPPED] == counts.q1
    assert by_class[PointClass.Q1_CLIPPED] == counts.ppg_clip_upper
    assert by_class[PointClass.Q3_CLIPPED] == counts.ppg_clip_lower
    assert sum(by_class.values()) == 400


def test_epoch_updates_run_on_the_page_thread_not_the_trainers(tmp_path) -> None:
    """The Observer contract: the trainer hands an epoch over and goes on; the folder listing
    (the lab's refresh) and the page's markdown happen on the control room's own thread."""
    import dataclasses
    import threading
    import time

    from ppg_core.trainer import Trainer

    recorder = Recorder()
    room = ControlRoom(Control(), port=free_port())
    try:
        config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=1, steps_per_epoch=200, num_envs=1,
                             max_iterations=2, value_iterations=1)  # fmt: skip
        Trainer(config, run_dir=tmp_path / "run", observers=[recorder, room]).run()
        deadline = time.monotonic() + 10  # the lab is made on the page's thread, maybe after the run returned
        while room.lab is None:
            assert time.monotonic() < deadline, "the run's start never reached the page"
            time.sleep(0.05)
        ran_on: list[str] = []

        def slow_refresh() -> None:
            ran_on.append(threading.current_thread().name)
            time.sleep(1.0)  # a slow disk

        room.lab.refresh = slow_refresh  # type: ignore[method-assign]
        started = time.perf_counter()
        room.on_epoch(dataclasses.replace(recorder.epochs[0], epoch=41))  # a line the run did not show
        assert time.perf_counter() - started < 0.2, "on_epoch waited for the page"
        deadline = time.monotonic() + 10
        while "epoch 41: return" not in room.events.content:
            assert time.monotonic() < deadline, "the epoch never reached the page"
            time.sleep(0.05)
        assert ran_on and set(ran_on) == {"control-room"}, ran_on
    finally:
        room.stop()
