"""One seam for the policy: a network of another shape, named in the config, goes everywhere.

Three hidden layers with ReLU instead of the paper's 64x64 tanh, set through ``TrainConfig``
alone (``--hidden-sizes 32 32 32 --activation relu``): the run trains with it, a kept epoch
re-runs in the what-if lab's engine to the record, the robot renderer acts with it, and eval
loads and evaluates it. Nothing else is told about the network: each of them rebuilds it with
:func:`ppg_core.networks.build_policy` from what the run folder stores.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from ppg_core.config import TrainConfig
from ppg_core.networks import Actor, GaussianPolicy, PolicySpec, build_policy
from ppg_core.trainer import Trainer
from ppg_core.whatif import load_kept_epoch, rerun_epoch
from ppg_viz.experiments.eval import MODES, evaluate_run
from ppg_viz.robot import RobotRenderer

from .conftest import Recorder

SPEC = PolicySpec(hidden_sizes=(32, 32, 32), activation="relu")


@pytest.fixture(scope="module")
def relu_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("seam") / "run"
    frames: list[tuple[int, int]] = []
    renderer = RobotRenderer(lambda epoch, frame, png, update, steps: frames.append((epoch, frame)),
                             every_epochs=1, frames=5, width=64, height=48)  # fmt: skip
    recorder = Recorder()

    class WaitForClips(Recorder):
        def on_epoch(self, record) -> None:
            renderer.wait_idle(60)

    config = TrainConfig(env="HopperBulletEnv-v0", epochs=2, steps_per_epoch=400, num_envs=2, max_iterations=6,
                         value_iterations=2, hidden_sizes=SPEC.hidden_sizes, activation=SPEC.activation,
                         robot_every=0, batch_first_epochs=2)  # fmt: skip
    trainer = Trainer(config, run_dir=run_dir, observers=[recorder, renderer, WaitForClips()])
    try:
        trainer.run()
        yield run_dir, trainer, recorder, renderer, frames
    finally:
        renderer.on_run_end()


def test_the_run_trains_the_network_its_config_names(relu_run) -> None:
    run_dir, trainer, recorder, _, _ = relu_run
    layers = list(trainer.policy.mean_net)
    assert [type(layer) for layer in layers] == [nn.Linear, nn.ReLU] * 3 + [nn.Linear]
    assert [layer.out_features for layer in layers if isinstance(layer, nn.Linear)] == [32, 32, 32, 3]
    assert len(recorder.epochs) == 2 and all(np.isfinite(epoch.kl_k1) for epoch in recorder.epochs)
    stored = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    assert PolicySpec.of_state(stored) == SPEC
    assert json.loads((run_dir / "config.json").read_text())["config"]["activation"] == "relu"


def test_a_kept_epoch_re_runs_to_the_record(relu_run) -> None:
    run_dir, _, recorder, _, _ = relu_run
    kept = load_kept_epoch(run_dir / "batches" / "epoch_00001.pt")
    assert PolicySpec.of_state(kept.state) == SPEC
    recorded = [record for record in recorder.iterations if record.epoch == 1]
    again = rerun_epoch(kept)
    assert len(again) == len(recorded)
    for snapshot, record in zip(again, recorded, strict=True):  # exact: the same machine re-runs it
        assert np.array_equal(snapshot.log_ratio.numpy(), record.log_ratio)


def test_the_robot_renderer_acts_with_it(relu_run) -> None:
    # The run records no simulator states (robot_every 0), so the render process acts with the
    # policy itself each epoch: it builds this network and loads the epoch's weights into it.
    _, _, _, renderer, frames = relu_run
    assert renderer.clips_requested == 2 and renderer.clips_from_states == 0 and not renderer.lost
    assert {epoch for epoch, _ in frames} == {0, 1} and len(frames) >= 2


def test_eval_loads_and_evaluates_it(relu_run) -> None:
    run_dir, _, _, _, _ = relu_run
    summary = evaluate_run(run_dir, episodes=2, seed=0, record=1)
    assert (run_dir / "eval.csv").is_file() and (run_dir / "eval.rrd").is_file()
    assert all(np.isfinite(summary[mode]["return_mean"]) for mode in MODES)


def test_a_network_numpy_cannot_evaluate_acts_through_the_module() -> None:
    """Acting is never limited to the layers numpy knows: any other mean network acts through torch."""
    torch.manual_seed(3)
    policy = build_policy(PolicySpec(hidden_sizes=(16,)), 6, 2)
    policy.mean_net = nn.Sequential(nn.Linear(6, 16), nn.LayerNorm(16), nn.SiLU(), nn.Linear(16, 2))
    actor = Actor.of(policy)
    assert actor.layers is None and actor.module is not None
    observations = np.random.default_rng(3).standard_normal((5, 6)).astype(np.float32)
    with torch.no_grad():
        expected = policy.mean_net(torch.from_numpy(observations)).numpy()
    np.testing.assert_allclose(actor.act(observations), expected, rtol=0, atol=1e-6)
    # Row by row, as the numpy path: an env's action does not depend on which envs share the call.
    assert np.array_equal(actor.act(observations), np.concatenate([actor.act(row[None]) for row in observations]))


def test_the_paper_network_is_the_default_and_acts_in_numpy() -> None:
    assert TrainConfig().policy_spec == PolicySpec() == PolicySpec((64, 64), "tanh", -0.5)
    policy = build_policy(PolicySpec(), 28, 8)
    assert isinstance(policy, GaussianPolicy) and Actor.of(policy).layers is not None
    assert Actor.of(build_policy(SPEC, 28, 8)).layers is not None, "ReLU MLPs act in numpy too"
    # A kept epoch or checkpoint from before specs were stored: hidden sizes only, tanh.
    assert PolicySpec.of_state({"hidden_sizes": [64, 64]}) == PolicySpec()
