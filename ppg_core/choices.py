"""The names the command line accepts and the defaults they imply, without torch.

``ppg-viz train`` checks its flags (:meth:`ppg_core.config.TrainConfig.validate`) before torch,
rerun or a simulator loads, so that bad input is said in a fraction of a second; the config
therefore names its choices from here. :mod:`ppg_core.algorithms` and :mod:`ppg_core.networks`
build on the same names (a test checks that the registry and these agree).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal

AlgorithmName = Literal["ppg", "ppo", "vpg", "ppg-nclip", "ppo-nclip"]
"""The names the CLI's ``--algo`` accepts: the keys of :data:`ppg_core.algorithms.ALGORITHMS`."""

DEFAULT_POLICY_ITERATIONS: Final[Mapping[AlgorithmName, int]] = {
    "ppg": 80,
    "ppo": 80,
    "vpg": 1,
    "ppg-nclip": 80,
    "ppo-nclip": 80,
}
"""n of Algorithm 1 unless ``--max-iterations`` says otherwise: the paper's 80 policy
iterations per epoch, and one gradient step for VPG (it is the vanilla policy gradient)."""

Activation = Literal["tanh", "relu"]
"""The hidden layers' nonlinearity (the paper's: tanh)."""
