"""ppg_viz.PlaneLogger, the API for any loop: its snapshots, its bad input, its live view."""

from __future__ import annotations

import re
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import Normal

import ppg_viz
from ppg_viz.api import PlaneLogError
from ppg_viz.rerun.rrd import read_run

N, B = 96, 32


def tiny_loop(plane: ppg_viz.PlaneLogger, *, rollouts: int = 2, passes: int = 2, seed: int = 0) -> None:
    """A Gaussian policy, minibatches of B, a few steps: enough to move d off the axis."""
    generator = torch.Generator().manual_seed(seed)
    mean = torch.zeros(N, 2, requires_grad=True)
    optimizer = torch.optim.SGD([mean], lr=0.5)
    for _ in range(rollouts):
        with torch.no_grad():
            old = Normal(mean.detach().clone(), torch.ones(N, 2))
            actions = old.loc + torch.randn(N, 2, generator=generator)
            log_prob_old = old.log_prob(actions).sum(1)
        advantages = torch.randn(N, generator=generator)
        plane.rollout(advantages=advantages, log_prob_old=log_prob_old, distribution_old=old,
                      evaluate=lambda actions=actions: (Normal(mean, torch.ones(N, 2)).log_prob(actions).sum(1),
                                                        Normal(mean, torch.ones(N, 2))))  # fmt: skip
        for _ in range(passes):
            for indices in torch.randperm(N, generator=generator).split(B):
                new = Normal(mean[indices], torch.ones(len(indices), 2))
                log_prob = new.log_prob(actions[indices]).sum(1)
                adv = advantages[indices]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                plane.step(indices=indices, advantages=adv, log_prob=log_prob, distribution=new)
                loss = -(torch.exp(log_prob - log_prob_old[indices]) * adv).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
    plane.close()


@pytest.mark.parametrize(("points", "every", "snapshots"), [
    ("loss", "epoch", 2 * 2), ("loss", "step", 2 * 2 * 3), ("rollout", "epoch", 2 * (1 + 2)), ("rollout", "step", 2 * (1 + 6)),
])  # fmt: skip
def test_each_mode_snapshots_where_it_says(tmp_path: Path, points, every, snapshots) -> None:
    tiny_loop(ppg_viz.PlaneLogger(tmp_path / "run", points=points, every=every))
    run = read_run(tmp_path / "run" / "run.rrd")
    assert len(run.points) == snapshots
    sizes = [row["log_ratio"].size for _, row in run.points.iterrows()]
    if points == "rollout" or every == "epoch":
        assert set(sizes) == {N}
    else:
        assert sizes[:3] == [B, 2 * B, 3 * B], "the pass's cloud assembles minibatch by minibatch"
    exact = run.scalar("kl/exact")["value"].to_numpy()
    assert np.all(np.isfinite(exact)) and exact.max() > 0
    if points == "rollout":
        first = run.points.sort_values("update").iloc[0]
        assert np.all(first["log_ratio"] == 0.0), "re-evaluated at theta_old: the same code path, d = 0"


def test_bad_input_stops_the_recording_in_one_line_and_training_goes_on(tmp_path: Path, capsys) -> None:
    cases = {
        "mismatch": lambda plane: plane.step(indices=torch.arange(4), advantages=torch.zeros(5), log_prob=torch.zeros(4)),
        "range": lambda plane: plane.step(indices=torch.arange(N, N + 4), advantages=torch.zeros(4), log_prob=torch.zeros(4)),
        "nan": lambda plane: plane.step(indices=torch.arange(4), advantages=torch.tensor([0.0, float("nan"), 0, 0]),
                                        log_prob=torch.zeros(4)),
        "grad": lambda plane: plane.rollout(advantages=torch.zeros(N), log_prob_old=torch.zeros(N, requires_grad=True)),
        "inf": lambda plane: plane.rollout(advantages=torch.zeros(N), log_prob_old=torch.full((N,), -float("inf"))),
    }  # fmt: skip
    expected = {
        "mismatch": "advantages has 5 values, expected 4",
        "range": "indices must pick samples 0..95",
        "nan": "advantages holds 1 NaN",
        "grad": "log_prob_old still requires grad",
        "inf": "log_prob_old holds 96 NaN or infinite",
    }
    for name, call in cases.items():
        plane = ppg_viz.PlaneLogger(tmp_path / name)
        plane.rollout(advantages=torch.randn(N), log_prob_old=torch.zeros(N))
        call(plane)  # no exception: the user's loop goes on
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ppg-viz: recording stopped: ") and expected[name] in err[0], err
        assert not plane.active
        plane.step(indices=torch.arange(4), advantages=torch.zeros(4), log_prob=torch.zeros(4))  # ignored now
        plane.close()
        assert read_run(tmp_path / name / "run.rrd").points.empty, "nothing of the bad call was written"


def test_a_folder_that_exists_is_never_touched(tmp_path: Path) -> None:
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(PlaneLogError, match="exists: give a new folder"):
        ppg_viz.PlaneLogger(tmp_path / "mine")
    assert [path.name for path in (tmp_path / "mine").iterdir()] == ["notes.txt"]
    with pytest.raises(PlaneLogError, match="clip_range must be in"):
        ppg_viz.PlaneLogger(tmp_path / "other", clip_range=2.0)
    assert not (tmp_path / "other").exists()


def test_serve_prints_a_loopback_address_and_stops(tmp_path: Path, capsys) -> None:
    plane = ppg_viz.PlaneLogger(tmp_path / "run", serve=True)
    url = re.search(r"(http://127\.0\.0\.1:\d+/\S*)", capsys.readouterr().out)
    assert url is not None
    assert urllib.request.urlopen(url.group(1), timeout=10).status == 200
    tiny_loop(plane, rollouts=1)
    assert plane.viewer is not None and plane.viewer.process.poll() is not None, "close() stops the server"
