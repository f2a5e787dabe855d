"""The what-if lab's panel on a real viser server: the record reproduced, a what-if re-run, refusals."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
import viser

from ppg_core.config import TrainConfig
from ppg_core.plane import PointClass
from ppg_core.trainer import Trainer
from ppg_viz.viser.lab import NO_EPOCH, WhatIfLab, kept_epochs
from ppg_viz.viser.plane_plot import plane_columns

from .conftest import Recorder, free_port


@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("lab") / "run"
    recorder = Recorder()
    config = TrainConfig(env="InvertedPendulumBulletEnv-v0", epochs=2, steps_per_epoch=400, num_envs=2, num_workers=1,
                         max_iterations=15, value_iterations=3, batch_first_epochs=2)  # fmt: skip
    Trainer(config, run_dir=run_dir, observers=[recorder]).run()
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        lab = WhatIfLab(server.gui, run_dir)
        lab.close()  # the lab loads the first kept epoch by itself: let that finish before the tests load others
        assert lab.kept is not None and lab.kept.epoch == 0
        yield run_dir, recorder, lab
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def test_lists_the_kept_epochs(lab_run) -> None:
    run_dir, _, lab = lab_run
    assert kept_epochs(run_dir) == [0, 1]
    assert lab.epoch_input.options == ("epoch 0", "epoch 1")
    assert kept_epochs(run_dir / "nowhere") == []
    assert NO_EPOCH not in lab.epoch_input.options


def test_the_recorded_side_is_the_record_exactly_and_is_drawn(lab_run) -> None:
    _, recorder, lab = lab_run
    assert lab.load(1)
    recorded = [record for record in recorder.iterations if record.epoch == 1]
    assert lab.recorded is not None and len(lab.recorded.snapshots) == len(recorded)
    for snapshot, record in zip(lab.recorded.snapshots, recorded, strict=True):
        # Exact on any CPU: the run and the re-run are both on this machine (see test_whatif.py).
        assert np.array_equal(snapshot.log_ratio.numpy(), record.log_ratio) and snapshot.stats == record.stats
    lab.iteration_input.value = len(recorded) - 1
    lab.show()
    expected = plane_columns(recorded[-1].advantages, recorded[-1].log_ratio, lab.recorded.lines())
    shown = lab.recorded_plane.data
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(shown, expected, strict=True))
    clipped_shown = int(np.isfinite(shown[1 + list(PointClass.OF_A_RULE).index(PointClass.Q1_CLIPPED)]).sum())
    assert clipped_shown == recorded[-1].stats.counts.ppg_clip_upper


def test_a_what_if_runs_under_the_form_and_a_bad_value_is_refused(lab_run) -> None:
    _, _, lab = lab_run
    assert lab.load(0)
    lab.algo_input.value = "ppg-nclip"
    lab.form.none_inputs["target_kl"].value = True
    lab.form.inputs["max_iterations"].value = 20
    assert lab.run_whatif()
    assert lab.whatif is not None and len(lab.whatif.snapshots) == 21
    assert not any(snapshot.early_stop for snapshot in lab.whatif.snapshots)
    assert "ppg-nclip: all 20 steps" in lab.summary.content
    before = lab.whatif
    lab.form.inputs["lower"].value = 0.1
    assert not lab.run_whatif()
    assert "refused, nothing re-run" in lab.message.content and "l_b (--lower) must be < 0" in lab.message.content
    assert lab.whatif is before, "a refused value changes nothing"
