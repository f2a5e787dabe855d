"""The lessons' engine: the bundled Ant batch and its cached re-runs.

The points the lessons show are a real roll-out: one kept epoch of an AntBulletEnv-v0 PPG run
(``assets/demo_batch_ant.pt``, made by :mod:`ppg_viz.lessons.make_demo_batch`), whose policy
iterations are re-run from theta_old under the learner's bounds by
:func:`ppg_core.whatif.rerun_epoch`. Re-runs are cached per (objective, bounds, target KL,
iterations), so scrubbing through the iterations is instant. Nothing here draws (no viser, no
rerun); :mod:`ppg_viz.lessons.views` turns a re-run into what the page draws.

The paper is Byun, Kim and Wang, "Proximal Policy Gradient: PPO with Policy Gradient",
AAAI 2021; docs/algorithms.md has its equations as this project uses them.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import torch

from ppg_core.algorithms import NO_CLIP, AlgorithmName, algorithm
from ppg_core.diagnostics import PlaneStatistics
from ppg_core.plane import PlaneCounts, plane_counts
from ppg_core.records import Settings
from ppg_core.whatif import KeptEpoch, load_kept_epoch, rerun_epoch


def _bundled(name: str) -> Path:
    """An asset: in the repository's ``assets/`` (a checkout or an editable install), else
    where a wheel puts it (``<prefix>/share/ppg-viz/assets``, pyproject's data-files)."""
    in_repository = Path(__file__).resolve().parents[2] / "assets" / name
    if in_repository.exists():
        return in_repository
    return Path(sys.prefix) / "share" / "ppg-viz" / "assets" / name


DEMO_BATCH_PATH: Final[Path] = _bundled("demo_batch_ant.pt")
"""The bundled batch (see :mod:`ppg_viz.lessons.make_demo_batch`)."""

LESSON_ITERATIONS: Final[int] = 80
"""n of Algorithm 1 for PPG and PPO: every lesson that iterates runs the paper's 80 steps."""

_CACHED_RUNS: Final[int] = 24
"""Re-runs kept per batch (about 1.3 MB each): enough to drag back and forth between bounds."""


@dataclass(frozen=True)
class IterationRun:
    """One re-run of the batch's policy iterations, as arrays ready to draw.

    Row ``k`` of every array is the snapshot before step ``k`` (row 0: theta = theta_old),
    the last row the snapshot after the last step (or where the early stop fired).
    """

    algo: AlgorithmName
    upper: float
    lower: float
    target_kl: float | None
    log_ratio: np.ndarray
    """``[K + 1, N]`` float32 d per snapshot, read-only."""
    statistics: tuple[PlaneStatistics, ...]
    """``K + 1`` diagnostics of the snapshots (the objective under this run's own bounds)."""
    early_stopped: bool

    @property
    def last_iteration(self) -> int:
        return self.log_ratio.shape[0] - 1

    @property
    def kl_k1(self) -> np.ndarray:
        """``[K + 1]`` k1 = mean(-d) per snapshot, Algorithm 1's early-stop quantity."""
        return np.array([stats.kl_k1 for stats in self.statistics])

    @property
    def objective(self) -> np.ndarray:
        """``[K + 1]`` the run's objective per snapshot (Fig. 1, red)."""
        return np.array([stats.objective for stats in self.statistics])


class DemoBatch:
    """A kept epoch to teach with, and a cache of its re-runs.

    Create it with :func:`load_demo_batch`. Safe to share between a page's callbacks: the
    cache is locked, and a re-run never changes the kept epoch.
    """

    def __init__(self, kept: KeptEpoch, path: Path) -> None:
        self.kept = kept
        self.path = path
        advantages = kept.state["advantages"].numpy().astype(np.float32, copy=True)
        advantages.flags.writeable = False
        self.advantages: np.ndarray = advantages
        """``[N]`` float32 A-hat, the x of every point (read-only)."""
        self._advantages_tensor = kept.state["advantages"]
        self._runs: OrderedDict[tuple[object, ...], IterationRun] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def env(self) -> str:
        return self.kept.env

    @property
    def epoch(self) -> int:
        return self.kept.epoch

    @property
    def samples(self) -> int:
        return self.kept.samples

    @property
    def obs_dim(self) -> int:
        return int(self.kept.state["obs_dim"])

    @property
    def act_dim(self) -> int:
        return int(self.kept.state["act_dim"])

    @property
    def settings(self) -> Settings:
        """The settings the batch's run had (the paper's: u_b 0.2, l_b -0.2, eps 0.2, target 0.015)."""
        return self.kept.settings

    def learner_settings(self, *, upper: float, lower: float) -> Settings:
        """The batch's settings under the learner's bounds, validated (PPG's Eq. 5 needs ``u_b > 0 > l_b``).

        Raises:
            SettingsError: (a ConfigError, a ValueError) naming the bad value, in the wording of
                :meth:`ppg_core.settings.Settings.validate`.
        """
        return dataclasses.replace(self.settings, upper=upper, lower=lower).validate()

    @property
    def clip_ratio(self) -> float:
        return self.kept.settings.clip_ratio

    def run(
        self,
        algo: AlgorithmName,
        *,
        upper: float,
        lower: float,
        target_kl: float | None,
        max_iterations: int = LESSON_ITERATIONS,
    ) -> IterationRun:
        """The batch's policy iterations re-run from theta_old under these settings (cached).

        VPG, PPG-NCLIP and PPO-NCLIP ignore the bounds (their objectives do not clip), so their runs
        are cached once for all bounds; the returned run's ``upper``/``lower`` are then the
        batch's own.
        """
        learner = self.learner_settings(upper=upper, lower=lower)
        dataclasses.replace(learner, target_kl=target_kl, max_iterations=max_iterations).validate()
        if algorithm(algo).clip_rule is NO_CLIP:
            upper, lower = self.settings.upper, self.settings.lower
        key = (algo, float(upper), float(lower), target_kl, max_iterations)
        with self._lock:
            cached = self._runs.get(key)
            if cached is not None:
                self._runs.move_to_end(key)
                return cached
            run = self._rerun(algo, upper=upper, lower=lower, target_kl=target_kl, max_iterations=max_iterations)
            self._runs[key] = run
            if len(self._runs) > _CACHED_RUNS:
                self._runs.popitem(last=False)
            return run

    def _rerun(
        self, algo: AlgorithmName, *, upper: float, lower: float, target_kl: float | None, max_iterations: int
    ) -> IterationRun:
        # rerun_epoch starts every re-run from theta_old and a copy of the kept Adam state,
        # so equal settings give equal snapshots however often the learner re-runs.
        snapshots = rerun_epoch(
            self.kept, algo=algo, upper=upper, lower=lower, target_kl=target_kl, max_iterations=max_iterations
        )
        log_ratio = torch.stack([snapshot.log_ratio for snapshot in snapshots]).numpy().astype(np.float32)
        log_ratio.flags.writeable = False
        return IterationRun(
            algo=algo,
            upper=upper,
            lower=lower,
            target_kl=target_kl,
            log_ratio=log_ratio,
            statistics=tuple(snapshot.stats for snapshot in snapshots),
            early_stopped=snapshots[-1].early_stop,
        )

    def counts(self, log_ratio: np.ndarray, *, upper: float, lower: float) -> PlaneCounts:
        """Quadrant and clip counts of one snapshot under the learner's bounds (both rules)."""
        # torch.tensor copies: the views' arrays are read-only, which torch.from_numpy warns about.
        return plane_counts(
            self._advantages_tensor, torch.tensor(log_ratio), upper=upper, lower=lower, clip_ratio=self.clip_ratio
        )


def load_demo_batch(path: Path | None = None) -> DemoBatch:
    """Load the bundled Ant batch (default) or another kept epoch (``batches/epoch_XXXXX.pt``).

    Raises:
        ConfigError: the file is missing or is not a kept epoch.
    """
    path = DEMO_BATCH_PATH if path is None else path
    return DemoBatch(load_kept_epoch(path), path)
