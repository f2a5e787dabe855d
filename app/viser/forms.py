"""The settings form shared by the control room and the what-if lab: viser's numeric inputs, one validator.

The form has one number input per steerable setting, built from its declaration
(:data:`ppg_core.settings.SETTING_RANGES`, in the declarations' order): its label, min, max
and step, so the page offers the valid range, and a setting that may be None (the target KL:
never stop early) gets a "no ..." checkbox beside its number. The range's open ends (u_b > 0,
l_b < 0, eps in (0, 1)) cannot be said by a number input, and a browser clamps a typed value
to its min or max only on blur, so every value is checked again by
:meth:`ppg_core.settings.Settings.validate`: a value it refuses raises its
:class:`~ppg_core.settings.SettingsError`, whose one wording the page shows, and nothing is
applied (docs/algorithms.md, "Settings").
"""

from __future__ import annotations

import dataclasses

from ppg_core.control import Control
from ppg_core.settings import SETTING_RANGES, Settings


def number_input(gui, name: str, initial: float):
    """A viser number input for the setting ``name``, labelled by its symbol and range."""
    setting = SETTING_RANGES[name]
    # Floats even for the iteration count: viser casts an assigned value to the initial
    # value's type, which would truncate 2.5 to 2 instead of letting the validator refuse it.
    return gui.add_number(
        setting.label,
        float(initial),
        min=setting.minimum,
        max=setting.maximum,
        step=setting.step,
    )


class SettingsForm:
    """A number input per steerable setting (``inputs[name]``), and a "no ..." checkbox for each that may be None."""

    def __init__(self, gui) -> None:
        defaults = Settings()
        self.inputs = {}
        """The number input of each setting, by :class:`Settings` field name."""
        self.none_inputs = {}
        """The "no ..." checkbox of each setting that may be None (the value None)."""
        for name, setting in SETTING_RANGES.items():
            default = getattr(defaults, name)
            self.inputs[name] = number_input(gui, name, default if default is not None else setting.step)
            if setting.none_allowed:
                self.none_inputs[name] = gui.add_checkbox(f"no {setting.symbol} ({setting.none_means})", False)

    def show(self, settings: Settings) -> None:
        for name, number in self.inputs.items():
            value = getattr(settings, name)
            if name in self.none_inputs:
                self.none_inputs[name].value = value is None
            if value is not None:
                number.value = float(value)

    def settings(self) -> Settings:
        """The inputs as :class:`Settings`, validated: raises :class:`SettingsError` naming the first bad value."""
        values: dict[str, float | int | None] = {}
        for name, number in self.inputs.items():
            value = number.value
            if name in self.none_inputs and self.none_inputs[name].value:
                values[name] = None
            elif SETTING_RANGES[name].integer and float(value).is_integer():
                values[name] = int(value)  # 80.0 -> 80; a fraction stays, for validate() to refuse
            else:
                values[name] = value
        return Settings(**values).validate()  # type: ignore[arg-type]  # validate() checks every type

    def queue(self, control: Control) -> Settings:
        """Queue the inputs in ``control`` for the next epoch; returns what will apply (or raises SettingsError)."""
        return control.update(**dataclasses.asdict(self.settings()))
