"""The settings a person may steer between epochs: each declared once, with its range, flag, symbol and meaning.

A steerable setting is one field of :class:`Settings`, declared with :func:`steerable`: its
default, its valid range and its words (the paper's symbol, what it is, why a value is
refused, its ``--help`` text). Everything else derives from that declaration: the
command-line flag and its help (:class:`ppg_core.config.TrainConfig`, via
:func:`setting_help` and :func:`setting_default`), the one validator
(:meth:`Settings.validate`, used by the CLI, :meth:`ppg_core.control.Control.update` and the
app's forms, so a bad value gets the same message wherever it was typed), the control
messages, and the forms' inputs (:data:`SETTING_RANGES`). What u_b, l_b and eps bound:
docs/algorithms.md, "The objectives".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Final


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the problem and the fix."""


class SettingsError(ConfigError):
    """A steerable setting out of its range (:data:`SETTING_RANGES`); nothing was changed."""


@dataclass(frozen=True)
class SettingRange:
    """One steerable setting's declaration: its valid values ``minimum`` to ``maximum`` (None:
    unbounded on that side) and the words every place that shows or refuses it uses."""

    symbol: str
    """The paper's symbol, as the plane and the forms label it."""
    minimum: float | None
    maximum: float | None
    minimum_open: bool
    """True: the minimum itself is not allowed (``> minimum``)."""
    maximum_open: bool
    step: float
    """A step for numeric inputs."""
    integer: bool = False
    none_allowed: bool = False
    """None is a valid value (``target_kl``: never stop early)."""
    none_means: str = ""
    """What None means, for a form's checkbox."""
    why: str = ""
    """Said after the range when a value is refused."""
    meaning: str = ""
    """What the setting is, in a few words, for a form's label."""
    help: str = ""
    """The command line's ``--help`` text for the flag."""
    name: str = ""
    """The :class:`Settings` field (and so the config field); filled in from the declaration."""

    @property
    def flag(self) -> str:
        """The command-line flag that sets it: ``--`` and the field's name in kebab case."""
        return "--" + self.name.replace("_", "-")

    @property
    def label(self) -> str:
        """``u_b, PPG's upper bound (> 0)``: a form's label."""
        return f"{self.symbol}, {self.meaning} ({self.describe()})"

    def contains(self, value: float | int | None) -> bool:
        if value is None:
            return self.none_allowed
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):  # NaN, inf
            return False
        if self.integer and value != int(value):
            return False
        low_ok = self.minimum is None or (value > self.minimum if self.minimum_open else value >= self.minimum)
        high_ok = self.maximum is None or (value < self.maximum if self.maximum_open else value <= self.maximum)
        return low_ok and high_ok

    def describe(self) -> str:
        """``> 0``, ``in (0, 1)``, ``an integer >= 1``."""
        kind = "an integer " if self.integer else ""
        if self.minimum is not None and self.maximum is not None:
            left, right = "(" if self.minimum_open else "[", ")" if self.maximum_open else "]"
            text = f"{kind}in {left}{self.minimum:g}, {self.maximum:g}{right}"
        elif self.minimum is not None:
            text = f"{kind}{'>' if self.minimum_open else '>='} {self.minimum:g}"
        elif self.maximum is not None:
            text = f"{kind}{'<' if self.maximum_open else '<='} {self.maximum:g}"
        else:
            text = kind or "a number"
        return text + (" or None" if self.none_allowed else "")

    def message(self, value: object) -> str:
        """The one wording of a refusal, naming the plane's symbol and the flag."""
        reason = f": {self.why}" if self.why else ""
        return f"{self.symbol} ({self.flag}) must be {self.describe()}, got {value}{reason}"


_DECLARATION = "steerable"
"""The key of a :class:`Settings` field's metadata that holds its :class:`SettingRange`."""


def steerable(default: float | int | None, declaration: SettingRange) -> Any:
    """A :class:`Settings` field: its default and its declaration, in one place."""
    return dataclasses.field(default=default, metadata={_DECLARATION: declaration})


@dataclass(frozen=True)
class Settings:
    """The settings a person may steer between epochs (see :class:`ppg_core.control.Control`).

    Defaults are the paper's (Section "Algorithms and Settings"). Each field is a setting's
    whole declaration (:func:`steerable`).
    """

    upper: float = steerable(0.2, SettingRange(
        "u_b", 0.0, None, True, True, 0.01, why="PPG clips A >= 0 samples above a positive bound",
        meaning="PPG's upper bound",
        help="PPG's upper clip bound u_b > 0: samples with A >= 0 and d > u_b get zero gradient.",
    ))  # fmt: skip
    lower: float = steerable(-0.2, SettingRange(
        "l_b", None, 0.0, True, True, 0.01, why="PPG clips A < 0 samples below a negative bound",
        meaning="PPG's lower bound",
        help="PPG's lower clip bound l_b < 0: samples with A < 0 and d < l_b get zero gradient.",
    ))  # fmt: skip
    clip_ratio: float = steerable(0.2, SettingRange(
        "eps", 0.0, 1.0, True, True, 0.01, why="PPO clips the ratio r to [1 - eps, 1 + eps]",
        meaning="PPO's clip ratio", help="PPO's epsilon in (0, 1): the ratio is clipped to [1 - eps, 1 + eps].",
    ))  # fmt: skip
    target_kl: float | None = steerable(0.015, SettingRange(
        "target KL D_MC^Target", 0.0, None, True, True, 0.001, none_allowed=True, none_means="never stop early",
        why="the early stop's threshold on k1 = mean(-d); None never stops early",
        meaning="the early stop's KL threshold",
        help="Early stop: before each policy step, stop if mean(-d) (k1, Spinning Up's approx_kl) exceeds this "
        "(ppo, ppg, ppg-nclip, ppo-nclip; never vpg). The paper's D_MC^Target; no factor on top. None: never stop early.",
    ))  # fmt: skip
    max_iterations: int = steerable(80, SettingRange(
        "n", 1, None, False, True, 1, integer=True, meaning="policy iterations per epoch",
        help="Policy iterations (gradient steps) per epoch, n in Algorithm 1. "
        "Default: 80 for ppo/ppg/ppg-nclip/ppo-nclip, 1 for vpg.",
    ))  # fmt: skip
    pi_lr: float = steerable(3e-4, SettingRange(
        "pi_lr", 0.0, 1.0, True, False, 1e-5, meaning="the policy's Adam learning rate",
        help="Adam learning rate of the policy (full batch).",
    ))  # fmt: skip

    def validate(self) -> Settings:
        """Return ``self``, or raise :class:`SettingsError` naming the first value out of range."""
        for name, setting_range in SETTING_RANGES.items():
            value = getattr(self, name)
            if not setting_range.contains(value):
                raise SettingsError(setting_range.message(value))
        return self


SETTING_RANGES: Final[dict[str, SettingRange]] = {
    field.name: dataclasses.replace(field.metadata[_DECLARATION], name=field.name)
    for field in dataclasses.fields(Settings)
}
"""Each steerable setting's declaration, by :class:`Settings` field name, in the fields' order."""


def setting_help(name: str) -> str:
    """The ``--help`` text of a steerable setting's flag, from its declaration."""
    return SETTING_RANGES[name].help


def setting_default(name: str) -> Any:
    """A steerable setting's default, from its declaration."""
    return next(field.default for field in dataclasses.fields(Settings) if field.name == name)


@dataclass(frozen=True)
class KeepSchedule:
    """ "The first N epochs, then every k-th": which epochs keep something (a batch, a plane cloud)."""

    first_epochs: int
    """Epochs 0 .. first_epochs - 1 are kept."""
    every_epochs: int
    """... and every epoch divisible by this (> 0)."""

    def keeps(self, epoch: int) -> bool:
        return epoch < self.first_epochs or epoch % self.every_epochs == 0

    def describe(self) -> str:
        """The kept epochs in words: ``"0-2, every 50th"``, ``"0, every 2nd"``, ``"every 10th"``."""
        every = self.every_epochs
        suffix = "th" if every % 100 in (11, 12, 13) else {1: "st", 2: "nd", 3: "rd"}.get(every % 10, "th")
        first = "" if self.first_epochs <= 0 else "0, " if self.first_epochs == 1 else f"0-{self.first_epochs - 1}, "
        return f"{first}every {every}{suffix}"
