"""Every steerable setting is declared once and reachable, and refused alike, from each place a person types it.

For each declaration in :data:`ppg_core.settings.SETTING_RANGES` (nothing here lists the
settings by hand): the command line (``ppg-viz train --FLAG VALUE``, parsed by the CLI itself),
the control room's form (a real viser server) and :class:`ppg_core.control.Control` each take
a good value, and each refuses a value outside the range with the declaration's one message.
"""

from __future__ import annotations

import dataclasses

import pytest

from ppg_core.config import TrainConfig
from ppg_core.control import Control
from ppg_core.settings import SETTING_RANGES, SettingRange, Settings, SettingsError
from ppg_viz.commands import parse
from ppg_viz.viser.control_room import ControlRoom

from .conftest import free_port

NAMES = list(SETTING_RANGES)


def bad_value(setting: SettingRange) -> float | int:
    """A value just outside the declared range (its open end, or one step below a closed one)."""
    if setting.minimum is not None:
        below = setting.minimum if setting.minimum_open else setting.minimum - 1
        return int(below) if setting.integer else float(below)
    assert setting.maximum is not None
    return float(setting.maximum if setting.maximum_open else setting.maximum + 1)


def good_value(name: str) -> float | int:
    """A valid value other than the default: half of it."""
    default = getattr(Settings(), name)
    return default // 2 if SETTING_RANGES[name].integer else default / 2


@pytest.fixture(scope="module")
def room():
    control = Control()
    control.attach(TrainConfig().settings)
    room = ControlRoom(control, port=free_port())
    try:
        yield room
    finally:
        room.stop()


def test_every_declared_setting_is_a_config_field_with_the_declared_default() -> None:
    config_fields = {field.name: field for field in dataclasses.fields(TrainConfig)}
    for name, setting in SETTING_RANGES.items():
        assert name in config_fields, f"{setting.flag} has no TrainConfig field"
        assert setting.flag == "--" + name.replace("_", "-") and setting.symbol and setting.meaning and setting.help
    assert TrainConfig().settings == Settings(), "the config starts the run at the declared defaults"


@pytest.mark.parametrize("name", NAMES)
def test_the_command_line_takes_it_and_refuses_it(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    setting = SETTING_RANGES[name]
    good = good_value(name)
    assert getattr(parse(["train", setting.flag, str(good)]).config.settings, name) == good
    bad = bad_value(setting)
    with pytest.raises(SystemExit) as exited:
        parse(["train", setting.flag, str(bad)]).check()
    assert exited.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"ppg-viz: error: {setting.message(bad)}"]


@pytest.mark.parametrize("name", NAMES)
def test_the_form_takes_it_and_refuses_it(room: ControlRoom, name: str) -> None:
    setting, number = SETTING_RANGES[name], room.form.inputs[name]
    default = number.value
    try:
        number.value = float(bad_value(setting))
        assert room.apply_settings() is False
        assert room.message.content == f"**refused, nothing changed:** {setting.message(bad_value(setting))}"
        assert room.control.take_settings(TrainConfig().settings) is None, "nothing was queued"
        number.value = float(good_value(name))
        assert room.apply_settings() is True
        applied = room.control.take_settings(TrainConfig().settings)
        assert applied is not None and getattr(applied, name) == good_value(name)
        assert f"{setting.symbol} {good_value(name)}" in room.message.content
    finally:
        number.value = default


@pytest.mark.parametrize("name", NAMES)
def test_control_takes_it_and_refuses_it(name: str) -> None:
    setting = SETTING_RANGES[name]
    control = Control()
    control.attach(Settings())
    with pytest.raises(SettingsError) as refused:
        control.update(**{name: bad_value(setting)})
    assert str(refused.value) == setting.message(bad_value(setting))
    assert control.take_settings(Settings()) is None
    assert getattr(control.update(**{name: good_value(name)}), name) == good_value(name)


def test_none_where_declared_is_reachable_everywhere(room: ControlRoom) -> None:
    nullable = [name for name, setting in SETTING_RANGES.items() if setting.none_allowed]
    assert nullable == ["target_kl"]
    for name in nullable:
        flag = SETTING_RANGES[name].flag
        assert getattr(parse(["train", flag, "None"]).config.settings, name) is None
        control = Control()
        control.attach(Settings())
        assert getattr(control.update(**{name: None}), name) is None
        room.form.none_inputs[name].value = True
        try:
            assert room.apply_settings() is True
            applied = room.control.take_settings(TrainConfig().settings)
            assert applied is not None and getattr(applied, name) is None
        finally:
            room.form.none_inputs[name].value = False


def test_a_name_that_is_not_a_setting_is_refused() -> None:
    control = Control()
    control.attach(Settings())
    with pytest.raises(SettingsError, match="not a steerable setting"):
        control.update(entropy_bonus=0.1)
