"""ppg_core: VPG, PPO and PPG (Byun, Kim and Wang, AAAI 2021) with advantage-policy-plane diagnostics.

The core is a library with no viewer in it: build a :class:`ppg_core.config.TrainConfig`,
hand a :class:`ppg_core.trainer.Trainer` your observers, call ``run()``. The math is in
:mod:`ppg_core.algorithms` (the objectives), :mod:`ppg_core.plane`, :mod:`ppg_core.gaussian`,
:mod:`ppg_core.gae` and :mod:`ppg_core.diagnostics`.
"""

__version__ = "0.1.0"
