"""Stable-Baselines3 PPO in the advantage-policy plane, in one line (docs/integrations.md)::

    from ppg_viz.sb3 import PlaneCallback

    model.learn(100_000, callback=PlaneCallback("runs/sb3-hopper"))

SB3 runs no callback inside ``PPO.train()``, so the callback listens where ``train()`` already
calls out, without a fork and without a copy of ``train()``:

- ``on_rollout_end`` (after ``compute_returns_and_advantage``): the roll-out's advantages and
  pi_old's stored log-probabilities, flattened env-major as ``RolloutBuffer.get`` flattens
  them, and pi_old's distribution on the roll-out's states (one no-grad forward pass);
- the buffer's ``_get_samples(batch_inds)``, wrapped on this model's buffer only: which samples
  the minibatch holds (``get`` draws its permutation from numpy's global RNG; the callback
  draws nothing);
- the policy's ``evaluate_actions``, wrapped on this model's policy only: the new
  log-probabilities exactly as the loss gets them. The minibatch's advantages are normalised
  by SB3's own expression on the same float32 values, and the early stop's k3 is SB3's own.

Nothing changes what ``train()`` computes: the wrapped calls return SB3's own tensors, the
callback reads them under ``torch.no_grad`` and forks torch's RNG for its own forward passes,
so the same seed gives bit-identical parameters with and without it (tests/test_sb3.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3 import __version__ as sb3_version
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import obs_as_tensor
from torch.distributions import Distribution

from ppg_core.settings import KeepSchedule

from .api import Every, PlaneLogError, PlaneLogger, Points, Source

SUPPORTED = "stable_baselines3.PPO and its subclasses (sb3-contrib's MaskablePPO and RecurrentPPO are not yet)"


class PlaneCallback(BaseCallback):
    """Records SB3 PPO's advantage-policy plane into a ppg-viz run folder.

    Args:
        out: the run folder to create (never overwritten).
        points, every: which snapshots (:mod:`ppg_viz.api`): the points as the loss saw them
            (default), or the whole roll-out re-evaluated after every pass or every step.
        serve: serve the live view on loopback and print its address.
        env_id: recorded; read from the env's spec when not given.
        plane_epochs: which roll-outs keep their clouds in ``run.rrd`` (default: the first 3,
            then every 50th; every scalar is kept).
    """

    def __init__(
        self,
        out: str | Path,
        *,
        points: Points = "loss",
        every: Every = "epoch",
        serve: bool = False,
        open_browser: bool = False,
        env_id: str | None = None,
        plane_epochs: KeepSchedule | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.out = Path(out)
        self.points, self.every = points, every
        self.serve, self.open_browser = serve, open_browser
        self.env_id = env_id
        self.plane_epochs = plane_epochs
        self.plane: PlaneLogger | None = None
        self._batch: np.ndarray | None = None
        self._originals: dict[str, Any] = {}

    @property
    def ppo(self) -> PPO:
        """The model, checked to be PPO when training starts."""
        return cast(PPO, self.model)

    # ---- set-up ---------------------------------------------------------------------------------

    def _init_callback(self) -> None:
        model = self.model
        if not isinstance(model, PPO):
            raise PlaneLogError(
                f"PlaneCallback records PPO's clipped ratio; {type(model).__name__} has no probability ratio to "
                f"plot: supported are {SUPPORTED}"
            )
        if type(model.rollout_buffer) is not RolloutBuffer:
            raise PlaneLogError(
                f"PlaneCallback reads a plain RolloutBuffer, got {type(model.rollout_buffer).__name__} "
                "(dict observations are not supported yet)"
            )
        if self.plane is not None:  # a second learn() with the same callback goes on in the same run
            return
        model = self.ppo
        self.plane = PlaneLogger(
            self.out,
            clip_range=self._clip_range(),
            target_kl=model.target_kl,
            points=self.points,
            every=self.every,
            source=Source(
                library="stable-baselines3",
                version=sb3_version,
                iteration=(
                    f"one gradient step on a minibatch of {model.batch_size} samples; {model.n_epochs} passes "
                    f"(SB3's epochs) over each roll-out of {model.n_steps} x {model.n_envs} samples"
                ),
                advantage_normalisation=(
                    "per minibatch: (A - mean) / (std + 1e-8)" if model.normalize_advantage else "none"
                ),
            ),
            env_id=self.env_id or self._env_id(),
            seed=model.seed,
            config={
                "n_steps": model.n_steps,
                "n_envs": model.n_envs,
                "batch_size": model.batch_size,
                "n_epochs": model.n_epochs,
                "learning_rate": str(model.learning_rate),
                "gamma": model.gamma,
                "gae_lambda": model.gae_lambda,
                "ent_coef": model.ent_coef,
                "vf_coef": model.vf_coef,
                "max_grad_norm": model.max_grad_norm,
                "normalize_advantage": model.normalize_advantage,
                "early_stop": "k3 > 1.5 x target_kl, before the step (SB3)" if model.target_kl else "none",
            },
            serve=self.serve,
            open_browser=self.open_browser,
            plane_epochs=self.plane_epochs,
        )
        self._wrap(model)

    def _wrap(self, model: PPO) -> None:
        """Wrap this model's buffer's ``_get_samples`` and policy's ``evaluate_actions``
        (instance attributes: other models and the classes stay as they are)."""
        buffer, policy = model.rollout_buffer, model.policy
        get_samples, evaluate_actions = buffer._get_samples, policy.evaluate_actions
        self._originals = {"get_samples": get_samples, "evaluate_actions": evaluate_actions}

        def _get_samples(batch_inds: np.ndarray, env: Any = None) -> Any:
            self._batch = np.array(batch_inds, copy=True)
            return get_samples(batch_inds, env)

        def _evaluate_actions(obs: Any, actions: torch.Tensor) -> Any:
            if self.plane is not None:
                self.plane.after_step()  # a rollout-mode snapshot of the step just taken
            values, log_prob, entropy = evaluate_actions(obs, actions)
            batch, self._batch = self._batch, None
            if batch is not None and self.plane is not None:
                self._tell_step(batch, log_prob)
            return values, log_prob, entropy

        buffer._get_samples = _get_samples  # type: ignore[method-assign]
        policy.evaluate_actions = _evaluate_actions  # type: ignore[method-assign]

    def _unwrap(self) -> None:
        if self._originals and self.model is not None:
            # Deleting the instance attributes brings the class's methods back.
            for owner, name in ((self.ppo.rollout_buffer, "_get_samples"), (self.ppo.policy, "evaluate_actions")):
                if name in vars(owner):
                    delattr(owner, name)
        self._originals = {}

    # ---- the hooks SB3 calls --------------------------------------------------------------------

    def _on_step(self) -> bool:
        if self.plane is not None:
            for info in self.locals.get("infos", ()):
                episode = info.get("episode") if isinstance(info, dict) else None
                if episode is not None:  # Monitor's record of an episode that ended
                    self.plane.episode(episode["r"], episode["l"])
        return True

    def _on_rollout_start(self) -> None:
        if self.plane is not None:
            self.plane.after_step()  # the last step of the previous update has been taken

    @torch.no_grad()
    def _on_rollout_end(self) -> None:
        if self.plane is None:
            return
        model = self.ppo
        buffer = model.rollout_buffer
        flat = RolloutBuffer.swap_and_flatten  # how RolloutBuffer.get flattens: env-major
        n_steps, n_envs = buffer.buffer_size, buffer.n_envs
        observations = obs_as_tensor(flat(buffer.observations), model.device)
        actions = torch.as_tensor(flat(buffer.actions).astype(np.float32, copy=False), device=model.device)
        from gymnasium import spaces

        if isinstance(model.action_space, spaces.Discrete):
            actions = actions.long().flatten()  # as train() converts them
        policy = cast(ActorCriticPolicy, model.policy)

        def evaluate() -> tuple[torch.Tensor, Distribution | None]:
            training = policy.training
            policy.set_training_mode(False)  # the policy as it acts: no dropout, batch norm frozen
            try:
                distribution = policy.get_distribution(observations)
                return distribution.log_prob(actions), getattr(distribution, "distribution", None)
            finally:
                policy.set_training_mode(training)

        with torch.random.fork_rng(devices=[]):
            distribution_old = evaluate()[1]
        if not isinstance(distribution_old, Distribution):
            distribution_old = None
        starts = flat(buffer.episode_starts).reshape(n_envs, n_steps)
        episode = np.cumsum(starts, axis=1).astype(np.int64) + np.arange(n_envs)[:, None] * (n_steps + 1)
        self.plane.rollout(
            advantages=flat(buffer.advantages).reshape(-1),
            log_prob_old=flat(buffer.log_probs).reshape(-1),
            distribution_old=distribution_old,
            evaluate=evaluate,
            env_steps=int(self.num_timesteps),
            env_index=np.repeat(np.arange(n_envs, dtype=np.int32), n_steps),
            step_index=np.tile(np.arange(n_steps, dtype=np.int32), n_envs),
            episode_index=episode.reshape(-1) + self.plane_epoch_offset(n_envs, n_steps),
            clip_range=self._clip_range(),
        )

    def plane_epoch_offset(self, n_envs: int, n_steps: int) -> int:
        """Episode numbers unique over roll-outs (a roll-out numbers at most n_envs x (n_steps + 1))."""
        plane = self.plane
        return 0 if plane is None else plane.rollouts_told * n_envs * (n_steps + 1)

    def _on_training_end(self) -> None:
        if self.plane is not None:
            self.plane.close()
        self._unwrap()

    # ---- helpers --------------------------------------------------------------------------------

    def _tell_step(self, batch: np.ndarray, log_prob: torch.Tensor) -> None:
        model, plane = self.ppo, self.plane
        assert plane is not None
        with torch.no_grad():
            advantages = torch.as_tensor(model.rollout_buffer.advantages[batch].flatten(), device=model.device)
            if model.normalize_advantage and len(advantages) > 1:  # train()'s own expression
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
            early = False
            if model.target_kl is not None:  # train()'s k3 and its stop, before the step
                old = torch.as_tensor(model.rollout_buffer.log_probs[batch].flatten(), device=model.device)
                log_ratio = log_prob.detach() - old
                approx_kl = torch.mean((torch.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                early = bool(approx_kl > 1.5 * model.target_kl)
        distribution = getattr(model.policy.action_dist, "distribution", None)
        plane.step(
            indices=batch,
            advantages=advantages,
            log_prob=log_prob,
            distribution=distribution if isinstance(distribution, Distribution) else None,
            early_stop=early,
        )

    def _clip_range(self) -> float:
        clip = self.ppo.clip_range
        value = clip(self.ppo._current_progress_remaining) if callable(clip) else clip
        return float(value)

    def _env_id(self) -> str:
        try:
            spec = self.model.get_env().get_attr("spec")[0]  # type: ignore[union-attr]
        except Exception:
            return "unknown"
        return getattr(spec, "id", None) or "unknown"


__all__ = ["SUPPORTED", "PlaneCallback"]
