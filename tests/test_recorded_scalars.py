"""Each scalar path of run.rrd holds the quantity its name says, recomputed without the core.

A short real PPG run records through :class:`ppg_viz.rerun.recorder.RerunRecorder`. For the last
snapshot of each epoch, the test rebuilds pi_old (the kept epoch's theta_old) and pi_theta (the
epoch's final weights) and recomputes, in float64 and with the formulas written out here
(docs/algorithms.md), d, the KL estimators, the exact KL both ways, the entropy, the quadrant
and clip counts and the objective split; then it reads run.rrd back with rerun's own reader and
compares path by path. A recorder that wrote one quantity under another's name (KL under
``entropy``, say) fails here even though every path is present.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ppg_core.config import TrainConfig
from ppg_core.records import QueuedObserver
from ppg_core.settings import KeepSchedule
from ppg_core.trainer import Trainer
from ppg_viz.rerun.recorder import PlaneBudget, RerunRecorder
from ppg_viz.rerun.rrd import read_run

from .conftest import Recorder

UPPER, LOWER = 0.1, -0.1
"""Tight bounds, so that some samples are clipped within a few iterations."""
PI_LR = 1e-2
"""About 30 times the paper's, so that pi_theta moves far enough from pi_old for the KL estimators and
both directions of the exact KL to differ by more than the tolerance (a swap of two would show)."""


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("scalars") / "run"
    recorder = RerunRecorder(run_dir / "run.rrd", budget=PlaneBudget(KeepSchedule(first_epochs=2, every_epochs=50)))
    seen = Recorder()
    config = TrainConfig(env="HopperBulletEnv-v0", epochs=2, steps_per_epoch=400, num_envs=2, max_iterations=10,
                         value_iterations=2, pi_lr=PI_LR, upper=UPPER, lower=LOWER, target_kl=None, robot_every=0,
                         batch_first_epochs=2)  # fmt: skip
    Trainer(config, run_dir=run_dir, observers=[seen, QueuedObserver(recorder)]).run()
    return run_dir, seen, read_run(run_dir / "run.rrd")


def gaussian(weights: dict[str, torch.Tensor], observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(mean [N, A], log_std [A])`` of the tanh MLP policy, in float64 numpy from its raw weights."""
    hidden = observations.astype(np.float64)
    layers = sorted({int(name.split(".")[1]) for name in weights if name.startswith("mean_net.")})
    for position, index in enumerate(layers):
        weight = weights[f"mean_net.{index}.weight"].double().numpy()
        bias = weights[f"mean_net.{index}.bias"].double().numpy()
        hidden = hidden @ weight.T + bias
        if position < len(layers) - 1:
            hidden = np.tanh(hidden)
    return hidden, weights["log_std"].double().numpy()


def log_density(actions: np.ndarray, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    """log N(a; mean, diag(exp(log_std))^2), summed over action dimensions."""
    z = (actions - mean) / np.exp(log_std)
    return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(axis=1)


def kl_diagonal(mean_p: np.ndarray, log_std_p: np.ndarray, mean_q: np.ndarray, log_std_q: np.ndarray) -> float:
    """Mean over states of KL(p || q) between diagonal Gaussians."""
    var_p, var_q = np.exp(2 * log_std_p), np.exp(2 * log_std_q)
    per_dim = log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5
    return float(per_dim.sum(axis=1).mean())


@pytest.mark.parametrize("epoch", [0, 1])
def test_each_scalar_path_holds_its_own_quantity(recorded_run, epoch: int) -> None:
    run_dir, seen, run = recorded_run
    kept = torch.load(run_dir / "batches" / f"epoch_{epoch:05d}.pt", weights_only=True)
    final = next(record for record in seen.epochs if record.epoch == epoch)
    observations, actions = kept["observations"].numpy(), kept["actions"].numpy().astype(np.float64)
    advantages = kept["advantages"].numpy().astype(np.float64)
    mean_old, log_std_old = gaussian(kept["policy"], observations)
    mean_new, log_std_new = gaussian({k: torch.tensor(v) for k, v in final.policy_state.items()}, observations)
    d = log_density(actions, mean_new, log_std_new) - log_density(actions, mean_old, log_std_old)

    last = int(run.points[run.points["epoch"] == epoch]["iteration"].max())
    update = int(run.points[(run.points["epoch"] == epoch) & (run.points["iteration"] == last)]["update"].iloc[0])
    recorded_advantages, recorded_d = run.snapshot(update)
    np.testing.assert_allclose(recorded_advantages, advantages, rtol=1e-6)
    np.testing.assert_allclose(recorded_d, d, atol=2e-5)  # the run's float32 d against float64

    # Counts and the objective from the cloud as recorded (float32 d decides which side of a line).
    a, y = advantages, recorded_d.astype(np.float64)
    right = a >= 0
    delta = np.where(right, np.minimum(y, UPPER), np.maximum(y, LOWER))  # PPG's Eq. 5
    expected = {
        "kl/k1": (float(np.mean(-d)), 1e-6),
        "kl/mean_d": (float(np.mean(d)), 1e-6),
        "kl/k3": (float(np.mean(np.expm1(d) - d)), 1e-6),
        "kl/exact": (kl_diagonal(mean_new, log_std_new, mean_old, log_std_old), 1e-6),
        "kl/exact_reverse": (kl_diagonal(mean_old, log_std_old, mean_new, log_std_new), 1e-6),
        "entropy": (float(np.mean(0.5 * math.log(2 * math.pi * math.e) + log_std_new)), 1e-6),
        "objective/pos": (float((a * delta)[right].sum() / a.size), 1e-6),
        "objective/neg": (float((a * delta)[~right].sum() / a.size), 1e-6),
        "objective/all": (float((a * delta).sum() / a.size), 1e-6),
        "counts/q1": (int((right & (y > 0)).sum()), 0),
        "counts/q2": (int((~right & (y > 0)).sum()), 0),
        "counts/q3": (int((~right & (y < 0)).sum()), 0),
        "counts/q4": (int((right & (y < 0)).sum()), 0),
        "counts/axis": (int((y == 0).sum()), 0),
        "counts/clip_upper": (int((right & (y > UPPER)).sum()), 0),
        "counts/clip_lower": (int((~right & (y < LOWER)).sum()), 0),
    }
    assert expected["counts/clip_upper"][0] + expected["counts/clip_lower"][0] > 0, "the test needs clipped samples"
    assert expected["kl/exact"][0] > 1e-4, "pi_theta moved from pi_old"
    kls = sorted(expected[path][0] for path in ("kl/k1", "kl/k3", "kl/exact", "kl/exact_reverse"))
    assert min(np.diff(kls)) > 2 * 1e-6, f"the KL quantities must differ for the test to tell them apart: {kls}"
    for path, (value, tolerance) in expected.items():
        rows = run.scalar(path)
        recorded = rows[rows["update"] == update]["value"]
        assert len(recorded) == 1, f"{path}: one value at update {update}"
        assert recorded.iloc[0] == pytest.approx(value, abs=tolerance), f"{path} holds {recorded.iloc[0]}, not {value}"
    target = run.scalar("kl/target")
    assert math.isnan(target[target["update"] == update]["value"].iloc[0]), "no early stop: the target is NaN"
