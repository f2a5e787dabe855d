"""CleanRL's ``ppo_continuous_action.py`` with docs/integrations.md's four lines.

The loop below keeps CleanRL's structure and names (time-major buffers flattened into
``b_*``, per-minibatch advantage normalisation, ``logratio = newlogprob - b_logprobs[mb_inds]``,
the k3 ``approx_kl`` and the once-per-epoch target-KL stop), shortened to a test's size, on a
real gymnasium env. The lines marked ``# ppg-viz`` are the documented ones. The test checks
the recording against what the loop itself computed, bit for bit (one process, the same
float32 values: any CPU).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions.normal import Normal

import ppg_viz
from ppg_viz.rerun.rrd import read_run

NUM_ENVS, NUM_STEPS, NUM_MINIBATCHES, UPDATE_EPOCHS, ITERATIONS = 2, 128, 4, 3, 3
CLIP_COEF, TARGET_KL = 0.2, None


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        super().__init__()
        obs, act = np.prod(envs.single_observation_space.shape), np.prod(envs.single_action_space.shape)
        self.critic = nn.Sequential(layer_init(nn.Linear(obs, 64)), nn.Tanh(), layer_init(nn.Linear(64, 1), std=1.0))
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs, 64)), nn.Tanh(), layer_init(nn.Linear(64, act), std=0.01)
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None):
        action_mean = self.actor_mean(x)
        probs = Normal(action_mean, torch.exp(self.actor_logstd.expand_as(action_mean)))
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def cleanrl_ppo(run_dir: Path, seen: dict[str, list]) -> None:
    torch.manual_seed(1)
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.RecordEpisodeStatistics(gym.make("Pendulum-v1")) for _ in range(NUM_ENVS)]
    )
    agent = Agent(envs)
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-3, eps=1e-5)
    plane = ppg_viz.PlaneLogger(run_dir, clip_range=CLIP_COEF, target_kl=TARGET_KL, source="cleanrl")  # ppg-viz
    batch_size = NUM_ENVS * NUM_STEPS
    minibatch_size = batch_size // NUM_MINIBATCHES
    obs = torch.zeros((NUM_STEPS, NUM_ENVS, *envs.single_observation_space.shape))
    actions = torch.zeros((NUM_STEPS, NUM_ENVS, *envs.single_action_space.shape))
    logprobs, rewards, dones, values = (torch.zeros((NUM_STEPS, NUM_ENVS)) for _ in range(4))
    global_step = 0
    next_obs, _ = envs.reset(seed=1)
    next_obs, next_done = torch.Tensor(next_obs), torch.zeros(NUM_ENVS)
    for _iteration in range(ITERATIONS):
        for step in range(NUM_STEPS):
            global_step += NUM_ENVS
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step], logprobs[step] = action, logprob
            next_obs, reward, terminations, truncations, infos = envs.step(action.cpu().numpy())
            next_done = np.logical_or(terminations, truncations)
            rewards[step] = torch.tensor(reward).view(-1)
            next_obs, next_done = torch.Tensor(next_obs), torch.Tensor(next_done)
            if "episode" in infos:
                for index in np.flatnonzero(infos["_episode"]):
                    plane.episode(infos["episode"]["r"][index], infos["episode"]["l"][index])  # ppg-viz
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(NUM_STEPS)):
                nextnonterminal = 1.0 - (next_done if t == NUM_STEPS - 1 else dones[t + 1])
                nextvalues = next_value if t == NUM_STEPS - 1 else values[t + 1]
                delta = rewards[t] + 0.99 * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + 0.99 * 0.95 * nextnonterminal * lastgaelam
            returns = advantages + values
        b_obs = obs.reshape((-1, *envs.single_observation_space.shape))
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1, *envs.single_action_space.shape))
        b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
        plane.rollout(advantages=b_advantages, log_prob_old=b_logprobs, env_steps=global_step)  # ppg-viz
        b_inds = np.arange(batch_size)
        clipfracs = []
        for _epoch in range(UPDATE_EPOCHS):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb_inds = b_inds[start : start + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > CLIP_COEF).float().mean().item()]
                mb_advantages = b_advantages[mb_inds]
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
                plane.step(indices=mb_inds, advantages=mb_advantages, log_prob=newlogprob)  # ppg-viz
                seen["pairs"].append((mb_inds.copy(), mb_advantages.detach().clone(), logratio.detach().clone()))
                pg_loss = torch.max(
                    -mb_advantages * ratio, -mb_advantages * torch.clamp(ratio, 1 - CLIP_COEF, 1 + CLIP_COEF)
                ).mean()
                v_loss = 0.5 * ((newvalue.view(-1) - b_returns[mb_inds]) ** 2).mean()
                loss = pg_loss - 0.0 * entropy.mean() + v_loss * 0.5
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                optimizer.step()
            if TARGET_KL is not None and approx_kl > TARGET_KL:
                break
        seen["clipfracs"].append(float(np.mean(clipfracs)))
        del b_values
    plane.close()  # ppg-viz: optional, the file is also closed at exit
    envs.close()


@pytest.fixture(scope="module")
def cleanrl_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cleanrl") / "run"
    seen: dict[str, list] = {"pairs": [], "clipfracs": []}
    cleanrl_ppo(run_dir, seen)
    return read_run(run_dir / "run.rrd"), seen, run_dir


def test_one_snapshot_per_epoch_holding_what_the_loss_used(cleanrl_run) -> None:
    run, seen, _ = cleanrl_run
    per_pass = NUM_MINIBATCHES
    assert len(run.points) == ITERATIONS * UPDATE_EPOCHS
    for number, (_, row) in enumerate(run.points.sort_values("update").iterrows()):
        steps = seen["pairs"][number * per_pass : (number + 1) * per_pass]
        indices = np.concatenate([inds for inds, _, _ in steps])
        order = np.argsort(indices)
        assert np.array_equal(indices[order], np.arange(NUM_ENVS * NUM_STEPS)), "a pass sees every sample once"
        np.testing.assert_array_equal(row["advantage"], torch.cat([a for _, a, _ in steps]).numpy()[order])
        np.testing.assert_array_equal(row["log_ratio"], torch.cat([d for _, _, d in steps]).numpy()[order])
        assert row["epoch"] == number // UPDATE_EPOCHS and row["pass"] == number % UPDATE_EPOCHS


def test_first_step_is_on_the_axis_and_the_band_count_is_cleanrls_clipfrac(cleanrl_run) -> None:
    run, seen, run_dir = cleanrl_run
    health = run.scalar("health/max_abs_d_first_step")["value"].to_numpy()
    assert np.all(health < 1e-6), health
    band = run.scalar("counts/outside_band")
    for rollout, clipfrac in enumerate(seen["clipfracs"]):
        ours = band[band["epoch"] == rollout]["value"].sum() / (UPDATE_EPOCHS * NUM_ENVS * NUM_STEPS)
        assert ours == pytest.approx(clipfrac, abs=1e-6)
    returns = run.scalar("epoch/return/mean")
    # Pendulum's 200-step episodes end during the second roll-out's collection: they are its.
    assert list(returns["epoch"]) == [1] and returns["value"].iloc[0] < 0
    assert '"source": "cleanrl"' in (run_dir / "config.json").read_text()
