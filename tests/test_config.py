"""Tests of avatar.config: presets and overrides."""

from __future__ import annotations

import dataclasses
import json

import pytest

from avatar.config import PRESETS, BuildConfig, ExportConfig, preset
from avatar.errors import AvatarError, ConfigError


def test_three_presets_exist_with_their_names():
    assert set(PRESETS) == {"fast", "balanced", "high"}
    for name, cfg in PRESETS.items():
        assert isinstance(cfg, BuildConfig)
        assert cfg.preset == name
        assert preset(name) == cfg


@pytest.mark.parametrize("name", ["fast", "balanced", "high"])
def test_presets_are_frozen(name):
    cfg = preset(name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.person = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.fit.seed = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.export.formats = ("obj",)


def test_presets_are_ordered_by_cost():
    f, b, h = PRESETS["fast"], PRESETS["balanced"], PRESETS["high"]
    assert f.fit.iterations_full < b.fit.iterations_full < h.fit.iterations_full
    assert f.fit.iterations_camera < b.fit.iterations_camera < h.fit.iterations_camera
    assert f.texture.size < b.texture.size < h.texture.size
    assert f.render.size < b.render.size < h.render.size


def test_unknown_preset_names_the_choices():
    with pytest.raises(ConfigError) as info:
        preset("nope")
    msg = str(info.value)
    assert "nope" in msg
    for name in ("fast", "balanced", "high"):
        assert name in msg
    assert isinstance(info.value, AvatarError) and info.value.exit_code == 2


def test_override_top_level_field():
    cfg = preset("fast", person=2)
    assert cfg.person == 2
    assert cfg.preset == "fast"
    assert cfg.fit == PRESETS["fast"].fit
    assert PRESETS["fast"].person is None  # the preset itself is untouched


def test_override_nested_config():
    cfg = preset("balanced", export=ExportConfig(formats=("glb", "obj")))
    assert cfg.export.formats == ("glb", "obj")
    assert PRESETS["balanced"].export.formats == ("glb",)


def test_unknown_field_raises_config_error():
    with pytest.raises(ConfigError, match=r"unknown config field.*'colour'"):
        preset("high", colour="red")


def test_unknown_field_checked_after_known_ones():
    with pytest.raises(ConfigError, match="bogus"):
        preset("fast", person=1, bogus=True)


@pytest.mark.parametrize("name", ["fast", "balanced", "high"])
def test_to_dict_is_json_serialisable(name):
    cfg = preset(name, person=0)
    d = cfg.to_dict()
    text = json.dumps(d)
    back = json.loads(text)
    assert back["preset"] == name
    assert back["person"] == 0
    assert back["fit"]["iterations_full"] == cfg.fit.iterations_full
    assert back["texture"]["size"] == cfg.texture.size
    assert back["export"]["formats"] == list(cfg.export.formats)
    assert set(back) == {f.name for f in dataclasses.fields(BuildConfig)}


def test_settings_are_applied_with_the_fields_types():
    from avatar.config import with_settings

    c = with_settings(preset("balanced"), ["body_network.smooth_cells=1.5",
                                           "body_network.octree=false", "fit.iterations_full=7"])
    assert c.body_network.smooth_cells == 1.5 and c.body_network.octree is False
    assert c.fit.iterations_full == 7 and isinstance(c.fit.iterations_full, int)
    assert c.texture == preset("balanced").texture


def test_none_turns_an_optional_setting_off_and_a_value_back_on():
    from avatar.config import with_settings

    off = with_settings(preset("balanced"), ["fit.threads=none", "fit.lift_network=None"])
    assert off.fit.threads is None and off.fit.lift_network is None
    on = with_settings(off, ["fit.threads=2", "fit.lift_network=limb_lift"])
    assert on.fit.threads == 2 and on.fit.lift_network == "limb_lift"
    with pytest.raises(ConfigError, match="'none' is not a int"):
        with_settings(preset("balanced"), ["fit.iterations_full=none"])


@pytest.mark.parametrize("setting, message", [
    ("smooth_cells=1", "setting 'smooth_cells=1' is not SECTION.FIELD=VALUE "
                       "(e.g. body_network.smooth_cells=1.0)"),
    ("nothing.x=1", "setting 'nothing.x=1': no config section 'nothing'"),
    ("body_network.octree=maybe", "setting 'body_network.octree=maybe': 'maybe' is not a bool"),
    ("fit.iterations_full=a", "setting 'fit.iterations_full=a': 'a' is not a int"),
])
def test_bad_settings_say_what_is_wrong(setting, message):
    from avatar.config import with_settings

    with pytest.raises(ConfigError) as info:
        with_settings(preset("balanced"), [setting])
    assert str(info.value) == message


def test_an_unknown_setting_field_lists_the_known_ones():
    from avatar.config import with_settings

    with pytest.raises(ConfigError, match="body_network has no field 'smoothing'; known are"):
        with_settings(preset("balanced"), ["body_network.smoothing=1"])
