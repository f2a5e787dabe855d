"""CleanRL's ``ppo_continuous_action.py`` with docs/integrations.md's four lines, as a loop
tests/test_cleanrl.py runs in its own process and, as a script, in a child process.

The loop keeps CleanRL's structure and names (time-major buffers flattened into ``b_*``,
per-minibatch advantage normalisation, ``logratio = newlogprob - b_logprobs[mb_inds]``, the
k3 ``approx_kl`` and the once-per-epoch target-KL stop), shortened to a test's size, on a
real gymnasium env. The lines marked ``# ppg-viz`` are the documented ones.

As a script: ``python tests/cleanrl_loop.py RUN_DIR TOLD [ROLLOUT PASS STEP]`` runs it without
``plane.close()``, as a user's script that just ends.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions.normal import Normal

import ppg_viz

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


def cleanrl_ppo(run_dir: Path, seen: dict[str, list], *, close: bool = True, told: Path | None = None,
                wait_at: tuple[int, int, int] | None = None) -> None:
    """CleanRL's loop with the documented lines; ``close=False`` leaves the logger to the
    interpreter's exit. ``told``: a JSON line per call made to the logger (the roll-outs, and
    each step's epoch, pass and d), written before the call returns. ``wait_at``: (roll-out,
    pass, step) after which the loop writes ``told``'s ``.waiting`` file and sleeps, for a test
    to interrupt it there."""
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
        tell(told, {"rollout": _iteration})
        b_inds = np.arange(batch_size)
        clipfracs = []
        for update_epoch in range(UPDATE_EPOCHS):
            np.random.shuffle(b_inds)
            for step_number, start in enumerate(range(0, batch_size, minibatch_size)):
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
                tell(told, {"rollout": _iteration, "pass": update_epoch, "indices": mb_inds.tolist(),
                            "log_ratio": [float(value) for value in logratio.detach()]})
                if wait_at == (_iteration, update_epoch, step_number):
                    assert told is not None
                    told.with_suffix(".waiting").touch()
                    time.sleep(120)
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
    if close:
        plane.close()  # ppg-viz: optional, the file is also closed at exit
    envs.close()


def tell(told: Path | None, line: dict[str, object]) -> None:
    if told is not None:
        with told.open("a") as handle:
            handle.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    wait = tuple(int(value) for value in sys.argv[3:6]) if len(sys.argv) > 3 else None
    cleanrl_ppo(Path(sys.argv[1]), {"pairs": [], "clipfracs": []}, close=False, told=Path(sys.argv[2]),
                wait_at=wait)  # type: ignore[arg-type]
