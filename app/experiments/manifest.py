"""A grid's folder and its manifest, ``GRID_DIR/grid.json``: the grid's spec and each run's state.

Layout::

    GRID_DIR/grid.json                      the manifest (below), replaced atomically
    GRID_DIR/grid.log                       one line per finished or failed run
    GRID_DIR/runs/<env>/<algo>/s<seed>/     an ordinary run folder (config.json, progress.csv,
                                            checkpoints/, run.rrd, batches/, eval.csv, eval.json)
    GRID_DIR/report/                        what ``ppg-viz report`` writes

``grid.json``::

    {"format": 1,
     "spec": {"envs": [...], "algos": [...], "seeds": [...], "train": {TrainConfig fields shared by every run}},
     "commands": ["ppg-viz grid ...", ...],          every command line that ran this grid
     "runs": {"<env>/<algo>/s<seed>": {"state": "queued" | "running" | "done" | "failed",
                                       "error": "" | "the last error line", "epochs_done": int}}}

Only the grid's driver process writes the manifest; a run's own progress is in its run folder.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ppg_core.config import TrainConfig

MANIFEST_NAME = "grid.json"
MANIFEST_FORMAT = 1
RunState = Literal["queued", "running", "done", "failed"]

PER_RUN_FIELDS = ("env", "algo", "seed", "out", "resume")
"""TrainConfig fields the grid sets for each run (its axes and its folders)."""
EXECUTION_FIELDS = ("num_workers", "torch_threads")
"""TrainConfig fields that change how fast a run goes, not its numbers: left out of the spec,
so the same grid can resume on another machine with another --cpus-per-run."""


class GridInputError(ValueError):
    """Bad input to grid, eval or report: the message is one line naming the problem and the fix."""


@dataclass(frozen=True, order=True)
class RunKey:
    """One run of a grid: an (env, algo, seed) cell."""

    env: str
    algo: str
    seed: int

    @property
    def name(self) -> str:
        """``<env>/<algo>/s<seed>``: the manifest key, the run folder under runs/, the grid.rrd entity."""
        return f"{self.env}/{self.algo}/s{self.seed}"

    def run_dir(self, grid_dir: Path) -> Path:
        return grid_dir / "runs" / self.env / self.algo / f"s{self.seed}"


def parse_seeds(items: tuple[str, ...]) -> tuple[int, ...]:
    """Seeds from a list of integers and inclusive ranges, e.g. ``10000-10009 10020``; sorted, unique."""
    seeds: set[int] = set()
    for item in items:
        first, dash, last = item.partition("-")
        try:
            low = int(first)
            high = int(last) if dash else low
        except ValueError:
            raise GridInputError(f"--seeds {item!r} is malformed: give integers or ranges like 10000-10009") from None
        if high < low:
            raise GridInputError(f"--seeds {item!r} is an empty range: write the lower seed first, e.g. {high}-{low}")
        seeds.update(range(low, high + 1))
    if not seeds:
        raise GridInputError("--seeds is empty: give at least one seed, e.g. --seeds 10000-10002")
    return tuple(sorted(seeds))


def shared_train_fields(flags: TrainConfig) -> dict[str, Any]:
    """The spec's part of a TrainConfig: every field but the per-run and execution ones, JSON-ready."""
    return {name: value for name, value in flags.to_dict().items() if name not in PER_RUN_FIELDS + EXECUTION_FIELDS}


@dataclass(frozen=True)
class GridSpec:
    """What a grid runs: every (env, algo, seed) with the same shared train flags."""

    envs: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    train: dict[str, Any]
    """TrainConfig fields shared by every run (:func:`shared_train_fields`)."""

    def run_keys(self) -> list[RunKey]:
        return [RunKey(env, algo, seed) for env in self.envs for algo in self.algos for seed in self.seeds]

    def config_for(self, key: RunKey, run_dir: Path, *, resume: bool, execution: dict[str, int | None]) -> TrainConfig:
        """The run's TrainConfig: the shared flags, the run's cell, its folder and how it executes."""
        per_run = {"env": key.env, "algo": key.algo, "seed": key.seed, "out": str(run_dir)}
        per_run["resume"] = str(run_dir) if resume else None
        return TrainConfig.from_dict({**self.train, **per_run, **execution})

    def to_dict(self) -> dict[str, Any]:
        return {"envs": list(self.envs), "algos": list(self.algos), "seeds": list(self.seeds), "train": self.train}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GridSpec:
        return cls(tuple(data["envs"]), tuple(data["algos"]), tuple(int(s) for s in data["seeds"]), dict(data["train"]))


@dataclass
class RunEntry:
    state: RunState = "queued"
    error: str = ""
    epochs_done: int = 0


@dataclass
class Manifest:
    spec: GridSpec
    runs: dict[str, RunEntry]
    commands: list[str] = field(default_factory=list)

    @classmethod
    def new(cls, spec: GridSpec) -> Manifest:
        return cls(spec, {key.name: RunEntry() for key in spec.run_keys()})

    def counts(self) -> dict[RunState, int]:
        totals: dict[RunState, int] = {"done": 0, "running": 0, "failed": 0, "queued": 0}
        for entry in self.runs.values():
            totals[entry.state] += 1
        return totals

    def save(self, grid_dir: Path) -> None:
        payload = {
            "format": MANIFEST_FORMAT,
            "spec": self.spec.to_dict(),
            "commands": self.commands,
            "runs": {name: dataclasses.asdict(entry) for name, entry in self.runs.items()},
        }
        temporary = grid_dir / (MANIFEST_NAME + ".tmp")
        temporary.write_text(json.dumps(payload, indent=1))
        os.replace(temporary, grid_dir / MANIFEST_NAME)


def load_manifest(grid_dir: Path, *, what: str) -> Manifest:
    """Read ``GRID_DIR/grid.json``; :class:`GridInputError` if the folder is not a grid (``what`` names the command)."""
    path = grid_dir / MANIFEST_NAME
    if not grid_dir.exists():
        raise GridInputError(f"{what} {grid_dir}: no such folder; pass the --out of a ppg-viz grid")
    if not path.is_file():
        raise GridInputError(
            f"{what} {grid_dir}: not a grid folder (no {MANIFEST_NAME}); pass the --out of a ppg-viz grid"
        )
    try:
        data = json.loads(path.read_text())
        if data.get("format") != MANIFEST_FORMAT:
            raise GridInputError(
                f"{what} {grid_dir}: {MANIFEST_NAME} is of format {data.get('format')}, not {MANIFEST_FORMAT}"
            )
        spec = GridSpec.from_dict(data["spec"])
        runs = {name: RunEntry(**entry) for name, entry in data["runs"].items()}
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as error:
        raise GridInputError(f"{what} {grid_dir}: {MANIFEST_NAME} is unreadable ({error})") from None
    return Manifest(spec, runs, list(data.get("commands", [])))
