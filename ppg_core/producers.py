"""Who produced a run: ppg-viz's own trainer's :class:`ppg_core.records.Producer`, and the
package versions a run folder records."""

from __future__ import annotations

import importlib.metadata

from ppg_core.algorithms import algorithm
from ppg_core.choices import AlgorithmName
from ppg_core.records import Producer

TRAINER = "ppg-viz"


def trainer_producer(algo: AlgorithmName, version: str) -> Producer:
    """The trainer's runs: Algorithm 1, a full-batch policy step per iteration, the snapshot
    before each step and after the last (docs/algorithms.md)."""
    return Producer(
        name=TRAINER,
        version=version,
        clip_rule=algorithm(algo).clip_rule.name,
        points="iteration",
        iteration="one gradient step on the whole roll-out (Algorithm 1, line 8)",
        advantage_normalisation="once over the roll-out: (A - mean) / std (population std)",
    )


def package_versions() -> dict[str, str]:
    """The versions of ppg-viz and of what its runs depend on, ``not installed`` where absent."""
    versions = {}
    for name in ("ppg-viz", "torch", "numpy", "gymnasium", "pybullet", "pybullet-envs-gymnasium", "mujoco"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions
