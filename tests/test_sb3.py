"""Stable-Baselines3 PPO in the plane: training untouched, and the points are SB3's own.

SB3's values are captured independently of the callback: a test-only PPO subclass runs
``train()`` under a torch function mode that records the arguments of the ratio's
``torch.exp`` (SB3's log-ratio) and of ``advantages * ratio`` (the advantages the loss used),
and reads ``train/clip_fraction`` from SB3's own logger. The comparisons of d and A are bit for
bit: both sides run the same float32 operations on the same values in one process, so they
hold on any CPU.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO, SAC

from ppg_viz.api import PlaneLogError
from ppg_viz.rerun.rrd import read_run
from ppg_viz.sb3 import PlaneCallback

SETUP = {"n_steps": 256, "batch_size": 64, "n_epochs": 4, "learning_rate": 3e-3, "device": "cpu"}


class Captured(TorchFunctionMode):
    """Records SB3's log-ratio and the loss's advantages, minibatch by minibatch."""

    def __init__(self) -> None:
        super().__init__()
        self.log_ratios: list[torch.Tensor] = []
        self.advantages: list[torch.Tensor] = []
        self._ratio: torch.Tensor | None = None

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
        result = func(*args, **(kwargs or {}))
        if func is torch.exp and args[0].grad_fn is not None:  # ratio = th.exp(log_prob - old_log_prob); not log_std
            self.log_ratios.append(args[0].detach().clone())
            self._ratio = result
        elif func in (torch.Tensor.__mul__, torch.Tensor.mul) and len(args) == 2 and args[1] is self._ratio:
            self.advantages.append(args[0].detach().clone())  # policy_loss_1 = advantages * ratio
            self._ratio = None
        return result


class CapturingPPO(PPO):
    """PPO whose train() is SB3's own, watched from outside."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self.captured: list[Captured] = []
        self.clip_fractions: list[float] = []

    def train(self) -> None:
        with Captured() as captured:
            super().train()
        self.captured.append(captured)
        self.clip_fractions.append(self.logger.name_to_value["train/clip_fraction"])


def parameters(model: PPO) -> list[torch.Tensor]:
    return [parameter.detach().clone() for parameter in model.policy.parameters()]


def test_training_is_untouched_and_no_global_rng_is_drawn(tmp_path: Path) -> None:
    plain = PPO("MlpPolicy", "Pendulum-v1", seed=3, **SETUP)
    plain.learn(768)
    state_plain = np.random.get_state()[1].copy()
    watched = PPO("MlpPolicy", "Pendulum-v1", seed=3, **SETUP)
    watched.learn(768, callback=PlaneCallback(tmp_path / "run", points="rollout", every="step"))
    state_watched = np.random.get_state()[1].copy()
    for before, after in zip(parameters(plain), parameters(watched), strict=True):
        assert torch.equal(before, after)
    np.testing.assert_array_equal(state_plain, state_watched)  # SB3's permutations are numpy's global RNG
    assert "evaluate_actions" not in vars(watched.policy), "the wrapper goes when training ends"
    assert (tmp_path / "run" / "run.rrd").stat().st_size > 0


@pytest.fixture(scope="module")
def captured_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sb3") / "run"
    model = CapturingPPO("MlpPolicy", "Pendulum-v1", seed=0, clip_range=0.1, **SETUP)
    model.learn(3 * 256, callback=PlaneCallback(out))
    return model, read_run(out / "run.rrd"), out


def test_points_are_sb3s_log_ratio_and_advantages_bit_for_bit(captured_run) -> None:
    model, run, _ = captured_run
    passes_per_rollout = model.n_epochs
    minibatches = 256 // 64
    for rollout, captured in enumerate(model.captured):
        assert len(captured.log_ratios) == passes_per_rollout * minibatches
        snapshots = run.points[run.points["epoch"] == rollout].sort_values("update")
        assert len(snapshots) == passes_per_rollout
        for sgd_pass, (_, row) in enumerate(snapshots.iterrows()):
            chunk = slice(sgd_pass * minibatches, (sgd_pass + 1) * minibatches)
            d = torch.cat(captured.log_ratios[chunk]).numpy()
            a = torch.cat(captured.advantages[chunk]).numpy()
            # The pass's cloud holds each sample once, in sample order; SB3's minibatches are a
            # permutation of it: compare the (A, d) pairs as sets, exactly.
            ours = np.stack([row["advantage"], row["log_ratio"]], axis=1)
            theirs = np.stack([a, d], axis=1)
            np.testing.assert_array_equal(ours[np.lexsort(ours.T[::-1])], theirs[np.lexsort(theirs.T[::-1])])
        first = captured.log_ratios[0].abs().max().item()
        health = run.scalar("health/max_abs_d_first_step")
        assert health[health["epoch"] == rollout]["value"].iloc[0] == pytest.approx(first, abs=0)
        assert first < 1e-6, "theta = theta_old at the first step: d is float rounding only"


def test_outside_band_count_is_sb3s_clip_fraction_and_the_plane_tells_which_are_clipped(captured_run) -> None:
    model, run, out = captured_run
    band = run.scalar("counts/outside_band")
    clipped = run.scalar("counts/clip_upper")["value"].to_numpy() + run.scalar("counts/clip_lower")["value"].to_numpy()
    for rollout, fraction in enumerate(model.clip_fractions):
        ours = band[band["epoch"] == rollout]["value"].sum() / (model.n_epochs * 256)
        assert ours == pytest.approx(fraction, abs=1e-6)
    assert band["value"].sum() > 0, "clip_range 0.1 and lr 3e-3 move samples out of the band"
    # PPO's min() clips only Q1 above log(1 + eps) and Q3 below log(1 - eps): fewer than leave the band.
    assert np.all(clipped <= band["value"].to_numpy()) and clipped.sum() < band["value"].sum()
    for rollout, captured in enumerate(model.captured):
        for sgd_pass in range(model.n_epochs):
            chunk = slice(sgd_pass * 4, (sgd_pass + 1) * 4)
            d, a = torch.cat(captured.log_ratios[chunk]), torch.cat(captured.advantages[chunk])
            ratio = torch.exp(d)
            zero_gradient = ((a > 0) & (ratio > 1 + 0.1)) | ((a < 0) & (ratio < 1 - 0.1))
            row = (band["epoch"] == rollout).to_numpy().nonzero()[0][sgd_pass]
            assert clipped[row] == int(zero_gradient.sum())
    progress = (out / "progress.csv").read_text().splitlines()
    assert progress[0].split(",")[8] == "outside_band_fraction" and len(progress) == 4


def test_exact_kl_entropy_and_config_are_recorded(captured_run) -> None:
    _, run, out = captured_run
    exact = run.scalar("kl/exact")["value"].to_numpy()
    k3 = run.scalar("kl/k3")["value"].to_numpy()
    assert np.all(np.isfinite(exact)) and np.all(exact >= 0) and exact.max() > 0
    assert np.all(np.isfinite(run.scalar("entropy")["value"]))
    assert np.corrcoef(exact, k3)[0, 1] > 0.9, "k3 estimates the same KL (Pendulum's Gaussian)"
    config = (out / "config.json").read_text()
    for fact in ('"source": "stable-baselines3"', '"advantage_normalisation": "per minibatch', '"points": "loss"'):
        assert fact in config


def test_discrete_actions_rollout_mode(tmp_path: Path) -> None:
    model = PPO("MlpPolicy", "CartPole-v1", seed=0, **SETUP)
    model.learn(512, callback=PlaneCallback(tmp_path / "run", points="rollout"))
    run = read_run(tmp_path / "run" / "run.rrd")
    first = run.points[(run.points["epoch"] == 0)].sort_values("update").iloc[0]
    assert first["advantage"].shape == (256,) and np.abs(first["log_ratio"]).max() < 1e-6
    exact = run.scalar("kl/exact")["value"].to_numpy()
    assert np.all(np.isfinite(exact)) and exact.max() > 0  # Categorical's analytic KL
    assert len(run.points) == 2 * (1 + SETUP["n_epochs"]), "iteration 0, then one snapshot per pass"


def test_bad_input_says_one_line_and_writes_nothing(tmp_path: Path) -> None:
    sac = SAC("MlpPolicy", "Pendulum-v1", device="cpu", learning_starts=10)
    with pytest.raises(PlaneLogError, match=r"SAC has no probability ratio.*stable_baselines3\.PPO"):
        sac.learn(20, callback=PlaneCallback(tmp_path / "sac"))
    assert not (tmp_path / "sac").exists()
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("keep")
    with pytest.raises(PlaneLogError, match="exists: give a new folder"):
        PPO("MlpPolicy", "Pendulum-v1", **SETUP).learn(256, callback=PlaneCallback(taken))
    assert [path.name for path in taken.iterdir()] == ["mine.txt"]


def test_import_is_light_and_adds_no_app_module() -> None:
    script = (
        "import sys, torch, ppg_viz\n"
        "plane = ppg_viz.PlaneLogger(sys.argv[1], clip_range=0.2)\n"
        "plane.rollout(advantages=torch.randn(8), log_prob_old=torch.zeros(8))\n"
        "plane.step(indices=torch.arange(8), advantages=torch.randn(8), log_prob=torch.zeros(8))\n"
        "plane.close()\n"
        "heavy = [name for name in ('gymnasium', 'pybullet', 'mujoco', 'viser', 'ray') if name in sys.modules]\n"
        "import importlib.util\n"
        "print(heavy, importlib.util.find_spec('app'))\n"
    )
    with __import__("tempfile").TemporaryDirectory() as folder:
        result = subprocess.run(
            [sys.executable, "-c", script, str(Path(folder) / "run")], capture_output=True, text=True, cwd=folder
        )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[] None", "no heavy import, and no top-level module named app"


def test_a_policy_that_acts_otherwise_than_the_loss_sees_it_is_flagged(tmp_path: Path) -> None:
    """Dropout is off while SB3 collects (eval mode) and on in train(): at the first step
    theta = theta_old and still |d| is large, and the run's events say why it may be."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class DropoutFeatures(BaseFeaturesExtractor):
        def __init__(self, observation_space, features_dim: int = 32) -> None:
            super().__init__(observation_space, features_dim)
            self.net = torch.nn.Sequential(
                torch.nn.Linear(observation_space.shape[0], features_dim), torch.nn.Dropout(0.5), torch.nn.Tanh()
            )

        def forward(self, observations: torch.Tensor) -> torch.Tensor:
            return self.net(observations)

    model = PPO("MlpPolicy", "Pendulum-v1", seed=0, policy_kwargs={"features_extractor_class": DropoutFeatures},
                **SETUP)  # fmt: skip
    model.learn(256, callback=PlaneCallback(tmp_path / "run"))
    run = read_run(tmp_path / "run" / "run.rrd")
    assert run.scalar("health/max_abs_d_first_step")["value"].iloc[0] > 1e-2
    assert run.events["text"].str.contains("dropout, batch norm or a stochastic layer").any()
