"""ppg-viz: the advantage-policy plane of a policy-gradient update (Byun, Kim, Wang, AAAI 2021).

Installed as ``ppg_viz`` (the repository keeps it in ``app/``). The public API:

- :class:`ppg_viz.PlaneLogger` (:mod:`ppg_viz.api`): record the plane of your own PyTorch
  PPO loop (CleanRL's four lines are in docs/integrations.md);
- :class:`ppg_viz.sb3.PlaneCallback`: Stable-Baselines3 PPO in one line.

Importing this package loads nothing: the names load on first use, and recording loads torch,
numpy and rerun only (no simulator, viser or Ray).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .api import PlaneLogError, PlaneLogger, Source

__all__ = ["PlaneLogError", "PlaneLogger", "Source"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'ppg_viz' has no attribute {name!r}")
