"""The run folder a library's loop writes through :class:`ppg_viz.PlaneLogger`: ``config.json``,
``progress.csv`` and ``events.jsonl`` through :class:`ppg_core.run_files.RunFiles` (whole rows,
the trainer's fault behaviour), and ``run.rrd`` through the trainer's own recorder, with the
run's :class:`ppg_core.records.Producer` said once at its start."""

from __future__ import annotations

import importlib.metadata
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppg_core.algorithms import algorithm
from ppg_core.diagnostics import PlaneStatistics, snapshot_statistics
from ppg_core.plane import CLIP_RULES, PPG_CLIP, PPO_CLIP
from ppg_core.progress_tables import MINIBATCH_TABLE
from ppg_core.records import (
    EpochBatch,
    EventKind,
    EventRecord,
    IterationRecord,
    MinibatchRolloutRecord,
    Producer,
    RunInfo,
    frozen_array,
)
from ppg_core.run_files import RunFiles
from ppg_core.settings import KeepSchedule, Settings

from ..rerun.live import LiveView
from ..rerun.recorder import PlaneBudget, RerunRecorder
from ..rerun.viewer import RerunWebViewer
from .inputs import ratio_band_count
from .rollout import Rollout

OBJECTIVE_OF_RULE = {"ppo": "ppo", "ppg": "ppg", "none": "ppo-nclip"}
"""The algorithm table's row whose objective a loop with this rule computes: PPO's clipped
surrogate, PPG's, or PPO's ratio without its clip."""


class LibraryRun:
    """A library loop's run folder and recording: snapshots in, files and ``run.rrd`` out."""

    def __init__(
        self,
        run_dir: Path,
        *,
        producer: Producer,
        settings: Settings,
        config: dict[str, Any],
        env_id: str,
        versions: dict[str, str],
        live: LiveView | None,
        budget: PlaneBudget,
    ) -> None:
        self.run_dir = run_dir
        self.config = config
        self.viewer: RerunWebViewer | None = None
        """The live view's server, with ``serve``: stopped by :meth:`close`."""
        self.producer = producer
        self.settings = settings
        self.rule = CLIP_RULES[producer.clip_rule]
        self.reference_rule = PPG_CLIP if self.rule is not PPG_CLIP else PPO_CLIP
        """The other of PPO and PPG, drawn faintly and counted under ``counts/reference``."""
        self.objective = algorithm(OBJECTIVE_OF_RULE[producer.clip_rule])
        self.files = RunFiles.create_folder(run_dir, config, MINIBATCH_TABLE)
        self.recorder = RerunRecorder(run_dir / "run.rrd", live=live, budget=budget)
        self.update = 0
        """Snapshots so far: the next one's ``update``."""
        self._started = time.monotonic()
        self.recorder.on_run_start(
            RunInfo(
                config=config,
                producer=producer,
                env_id=env_id,
                start_epoch=0,
                run_dir=str(run_dir),
                versions=versions,
                settings=settings,
            )
        )

    @classmethod
    def start(
        cls,
        run_dir: Path,
        *,
        producer: Producer,
        settings: Settings,
        config: dict[str, Any],
        env_id: str,
        serve: bool,
        open_browser: bool,
        plane_epochs: KeepSchedule | None,
    ) -> LibraryRun:
        """The run folder, its recording and, with ``serve``, the live view on loopback.
        ``config.json`` holds what the run is (its producer and rule), its settings, then ``config``."""
        run_config: dict[str, Any] = {
            "source": producer.name,
            "source_version": producer.version,
            "iteration": producer.iteration,
            "advantage_normalisation": producer.advantage_normalisation,
            "points": producer.points,
            "every": config.get("every"),
            "points_meaning": producer.points_meaning,
            "rule": producer.clip_rule,
            "clip_range": settings.clip_ratio,
            "target_kl": settings.target_kl,
            "ppg_upper": settings.upper,
            "ppg_lower": settings.lower,
            **config,
        }
        viewer, live = None, None
        if serve:
            from ..rerun.viewer import RerunWebViewer
            from ..serving import announce

            viewer = RerunWebViewer.start(host="127.0.0.1")
            live = LiveView(viewer, run_dir / "run.rrd")
            announce("ppg-viz: the plane, live", viewer.url, open_browser=open_browser)
        versions = {"torch": torch.__version__, "numpy": np.__version__, "ppg-viz": package_version("ppg-viz")}
        if producer.version:
            versions[producer.name] = producer.version
        run = cls(
            run_dir, producer=producer, settings=settings, config=run_config, env_id=env_id, versions=versions,
            live=live, budget=PlaneBudget(plane_epochs) if plane_epochs is not None else PlaneBudget(),
        )  # fmt: skip
        run.viewer = viewer
        return run

    def statistics(
        self, advantages: torch.Tensor, log_ratio: torch.Tensor, kl: np.ndarray, kl_reverse: np.ndarray, entropy: np.ndarray
    ) -> PlaneStatistics:
        # The terms of the loop's own objective at (A, d): logp - logp_old = d, in float64.
        d = log_ratio.double()
        terms = self.objective.terms(d, torch.zeros_like(d), advantages.double(), self.settings)
        return snapshot_statistics(
            advantages=advantages,
            log_ratio=log_ratio,
            terms=terms,
            settings=self.settings,
            kl_exact=float(kl.mean()) if kl.size else math.nan,
            kl_exact_reverse=float(kl_reverse.mean()) if kl_reverse.size else math.nan,
            entropy=float(entropy.mean()) if entropy.size else math.nan,
        )

    def snapshot(
        self,
        rollout: Rollout,
        chosen: np.ndarray,
        advantages: np.ndarray,
        log_ratio: np.ndarray,
        statistics: PlaneStatistics,
        *,
        final: bool,
        early_stop: bool,
    ) -> None:
        """One snapshot of the chosen samples at (A, d), to the recording."""
        batch = EpochBatch(
            epoch=rollout.epoch,
            advantages=frozen_array(advantages.astype(np.float32, copy=True)),
            env_index=frozen_array(rollout.env_index[chosen]),
            step_index=frozen_array(rollout.step_index[chosen]),
            episode_index=frozen_array(rollout.episode_index[chosen]),
        )
        upper, lower = statistics.counts.clipped(self.reference_rule)
        reference = f"counts/reference/{self.reference_rule.name}"
        record = IterationRecord(
            update=self.update,
            epoch=rollout.epoch,
            iteration=rollout.snapshots,
            env_steps=rollout.env_steps,
            batch=batch,
            log_ratio=frozen_array(log_ratio.astype(np.float32, copy=True)),
            stats=statistics,
            early_stop=early_stop,
            final=final,
            settings=self.settings,
            pass_index=rollout.passes,
            minibatch=rollout.steps,
            producer_scalars={
                "counts/outside_band": float(ratio_band_count(torch.from_numpy(log_ratio), self.settings.clip_ratio)),
                f"{reference}_clip_upper": float(upper),
                f"{reference}_clip_lower": float(lower),
                "health/max_abs_d_first_step": rollout.max_abs_d_first_step,
            },
        )
        self.update += 1
        rollout.snapshots += 1
        self.recorder.on_iteration(record)

    def flush(self) -> None:
        """Every snapshot so far into the file (at each pass's end: a loop killed outright keeps its finished passes)."""
        self.recorder.flush()

    def end_rollout(self, rollout: Rollout) -> None:
        """The roll-out's record: to progress.csv (one whole row) and to the recording."""
        band = rollout.outside_band / rollout.stepped_samples if rollout.stepped_samples else math.nan
        record = MinibatchRolloutRecord(
            epoch=rollout.epoch,
            env_steps=rollout.env_steps,
            last_update=self.update - 1,
            episode_returns=frozen_array(np.asarray(rollout.episode_returns, np.float64)),
            episode_lengths=frozen_array(np.asarray(rollout.episode_lengths, np.float64)),
            stop_iteration=rollout.steps,
            wall_secs=time.monotonic() - self._started,
            passes=rollout.passes,
            outside_band_fraction=band,
            max_abs_d_first_step=rollout.max_abs_d_first_step,
        )
        self.files.append_epoch(record)
        self.recorder.on_epoch(record)

    def event(self, kind: EventKind, message: str, *, epoch: int, iteration: int) -> None:
        event = EventRecord(update=self.update, epoch=epoch, iteration=iteration, kind=kind, message=message)
        self.files.append_event(event)
        self.recorder.on_event(event)

    def close(self) -> None:
        self.recorder.on_run_end()
        if self.viewer is not None:
            self.viewer.stop()


def package_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
