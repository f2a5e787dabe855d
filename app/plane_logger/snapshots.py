"""The two meanings of a library loop's snapshot (docs/integrations.md, "What a snapshot's points are").

- :class:`LossSnapshots` (``points="loss"``): the points exactly as the loss saw them. Each
  minibatch's samples sit at the theta of the step that used them, with the advantage that
  step used; one pass over the roll-out assembles the whole cloud.
- :class:`RolloutSnapshots` (``points="rollout"``): the whole roll-out re-evaluated under
  ``torch.no_grad`` at the current theta, with the advantages normalised over the roll-out:
  the paper's meaning (Algorithm 1 evaluates the full batch at every iteration).

Both take what :class:`ppg_viz.PlaneLogger` was told of a step (``told``), and say when a
pass ends; the run (:class:`~ppg_viz.plane_logger.run.LibraryRun`) turns their snapshots into records.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import numpy as np
import torch
from torch.distributions import Distribution

from .distributions import exact_kl_and_entropy
from .inputs import as_vector
from .rollout import Rollout
from .run import LibraryRun

Every = Literal["epoch", "step"]


class Snapshots(Protocol):
    """What the logger's front asks of a kind of snapshot."""

    def begin(self, rollout: Rollout) -> None:
        """A new roll-out, before its first step."""

    def told(
        self, rollout: Rollout, picked: np.ndarray, advantages: torch.Tensor, log_ratio: torch.Tensor,
        distribution: Distribution | None, *, early_stop: bool,
    ) -> None:  # fmt: skip
        """What the loss of one step used (its samples ``picked``)."""

    def stepped(self, rollout: Rollout) -> None:
        """The step was taken (not an early stop's)."""

    def settle(self, rollout: Rollout) -> None:
        """The optimizer has stepped since the last call: a snapshot due after it is taken now."""

    def end_pass(self, rollout: Rollout) -> None:
        """A sample came again: the pass before is over."""

    def finish(self, rollout: Rollout) -> None:
        """The roll-out is over (the next one was told, or the logger closes)."""


class LossSnapshots:
    """``points="loss"``: per pass (``every="epoch"``) or per step, the pass's samples so far at
    the (A, d) their step's loss used."""

    def __init__(self, run: LibraryRun, every: Every) -> None:
        self.run, self.every = run, every

    def begin(self, rollout: Rollout) -> None:
        pass

    def told(
        self, rollout: Rollout, picked: np.ndarray, advantages: torch.Tensor, log_ratio: torch.Tensor,
        distribution: Distribution | None, *, early_stop: bool,
    ) -> None:  # fmt: skip
        rollout.seen[picked] = True
        rollout.pass_advantages[picked] = advantages.numpy()
        rollout.pass_log_ratio[picked] = log_ratio.numpy()
        if distribution is not None and rollout.distribution_old is not None:
            rollout.keep_distribution(distribution, torch.from_numpy(picked), picked)
        if self.every == "step":
            self._snapshot(rollout, early_stop=early_stop)
        elif rollout.seen.all():
            self.end_pass(rollout)

    def stepped(self, rollout: Rollout) -> None:
        pass

    def settle(self, rollout: Rollout) -> None:
        pass

    def end_pass(self, rollout: Rollout) -> None:
        if rollout.seen.any():
            if self.every == "epoch":
                self._snapshot(rollout, early_stop=False)
            rollout.passes += 1
            self.run.flush()
        rollout.start_pass()

    def finish(self, rollout: Rollout) -> None:
        if rollout.seen.any():  # a pass cut short (an early stop, or the loop's end)
            self.end_pass(rollout)

    def _snapshot(self, rollout: Rollout, *, early_stop: bool) -> None:
        chosen = np.flatnonzero(rollout.seen)
        advantages, log_ratio = rollout.pass_advantages[chosen], rollout.pass_log_ratio[chosen]
        statistics = self.run.statistics(
            torch.from_numpy(advantages), torch.from_numpy(log_ratio), *rollout.pass_kl_and_entropy(chosen)
        )
        self.run.snapshot(rollout, chosen, advantages, log_ratio, statistics, final=False, early_stop=early_stop)


class RolloutSnapshots:
    """``points="rollout"``: the whole roll-out re-evaluated before the first step and after
    every pass (``every="epoch"``) or every step, once the optimizer has stepped."""

    def __init__(self, run: LibraryRun, every: Every) -> None:
        self.run, self.every = run, every
        self.pending = False
        """A snapshot is due once the optimizer has stepped (taken at the next call)."""

    def begin(self, rollout: Rollout) -> None:
        self._snapshot(rollout, first=True)

    def told(
        self, rollout: Rollout, picked: np.ndarray, advantages: torch.Tensor, log_ratio: torch.Tensor,
        distribution: Distribution | None, *, early_stop: bool,
    ) -> None:  # fmt: skip
        rollout.seen[picked] = True

    def stepped(self, rollout: Rollout) -> None:
        if self.every == "step" or rollout.seen.all():
            self.pending = True

    def settle(self, rollout: Rollout) -> None:
        if not self.pending:
            return
        self.pending = False
        self._snapshot(rollout)
        if rollout.seen.all():  # that step ended a pass
            rollout.passes += 1
            rollout.start_pass()
            self.run.flush()

    def end_pass(self, rollout: Rollout) -> None:
        if rollout.seen.any():
            rollout.passes += 1
        rollout.start_pass()

    def finish(self, rollout: Rollout) -> None:
        self.settle(rollout)

    @torch.no_grad()
    def _snapshot(self, rollout: Rollout, *, first: bool = False) -> None:
        assert rollout.evaluate is not None
        with torch.random.fork_rng(devices=[]):  # the loop's random streams stay as they were
            log_prob, distribution = rollout.evaluate()
        count = rollout.count
        d = as_vector("evaluate()'s log_prob", log_prob, count, grad_ok=True) - rollout.log_prob_old
        if first:
            rollout.max_abs_d_first_step = float(d.abs().max())
        nan = np.full(count, math.nan)
        forward, reverse, entropy = nan, nan, nan
        if distribution is not None and rollout.distribution_old is not None:
            kl = exact_kl_and_entropy(distribution, rollout.distribution_old, count)
            forward, reverse, entropy = (values.numpy() for values in kl)
        elif distribution is not None:
            entropy = exact_kl_and_entropy(distribution, distribution, count)[2].numpy()
        statistics = self.run.statistics(rollout.advantages, d, forward, reverse, entropy)
        chosen = np.arange(count)
        self.run.snapshot(
            rollout, chosen, rollout.advantages.numpy(), d.numpy(), statistics, final=False, early_stop=False
        )
