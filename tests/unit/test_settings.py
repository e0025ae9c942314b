"""Typed settings from mappings: every rejection names the source and the dotted key."""

from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass
from typing import Literal

import pytest
import yaml

from idc_planning.planner import PlannerSettings, SpeedProfile
from idc_planning.settings import SettingsError, describe, from_mapping, load_yaml, setting, to_mapping

SRC = "cfg/test.yaml"


@dataclass(frozen=True)
class Inner:
    gain: float = setting(1.0, ge=0.0, le=10.0, doc="a gain [-]")
    steps: int = setting(3, gt=0, lt=100, doc="a count")


@dataclass(frozen=True)
class Outer:
    name: str
    mode: Literal["fast", "slow"] = setting("fast")
    inner: Inner = setting(Inner())
    items: tuple[Inner, ...] = setting(())
    pair: tuple[float, float] = setting((0.0, 1.0))
    table: dict[str, float] = dataclasses.field(default_factory=dict)
    limit: float | None = setting(None, ge=0.0)
    flag: bool = setting(False)


def reject(data, key, *expected, cls=Outer):
    with pytest.raises(SettingsError) as exc:
        from_mapping(cls, data, source=SRC)
    msg = str(exc.value)
    assert exc.value.source == SRC and exc.value.key == key, msg
    assert msg.startswith(f"{SRC}: {key}: "), msg
    for text in expected:
        assert text in msg, msg
    return msg


def test_defaults_and_values():
    o = from_mapping(Outer, {"name": "a"}, source=SRC)
    assert o == Outer(name="a")
    o = from_mapping(
        Outer,
        {
            "name": "b",
            "mode": "slow",
            "inner": {"gain": 2, "steps": 5},
            "items": [{"gain": 0.5}, {}],
            "pair": [1, 2.5],
            "table": {"x": 1},
            "limit": 3,
            "flag": True,
        },
        source=SRC,
    )
    assert o.mode == "slow"
    assert o.inner == Inner(gain=2.0, steps=5)
    assert isinstance(o.inner.gain, float)  # an integer given for a float is converted
    assert o.items == (Inner(gain=0.5), Inner())
    assert o.pair == (1.0, 2.5)
    assert dict(o.table) == {"x": 1.0}
    assert isinstance(o.table, types.MappingProxyType)  # frozen all the way down
    assert o.limit == 3.0 and o.flag is True


def test_unknown_key():
    reject({"name": "a", "colour": "red"}, "colour", "unknown key", "expected one of", "'mode'")
    reject({"name": "a", "inner": {"gain": 1.0, "gian": 2.0}}, "inner.gian", "unknown key", "'gain'", "'steps'")
    reject({"name": "a", "items": [{}, {"stepz": 1}]}, "items[1].stepz", "unknown key")


def test_missing_key():
    reject({}, "name", "missing key", "str")


def test_wrong_type():
    reject({"name": 3}, "name", "expected a string", "3")
    reject({"name": "a", "inner": {"gain": "high"}}, "inner.gain", "expected a number", "'high'")
    reject({"name": "a", "inner": 5}, "inner", "expected a mapping", "Inner")
    reject({"name": "a", "items": {"gain": 1}}, "items", "expected a list")
    reject({"name": "a", "pair": [1.0]}, "pair", "expected a list of 2 items")
    reject({"name": "a", "pair": [1.0, "x"]}, "pair[1]", "expected a number")
    reject({"name": "a", "table": {"x": "y"}}, "table.x", "expected a number")
    reject({"name": "a", "flag": "yes"}, "flag", "expected true or false", "'yes'")
    reject({"name": "a", "flag": 1}, "flag", "expected true or false")
    reject({"name": "a", "limit": "none"}, "limit", "expected", "'none'")
    reject({"name": "a", "inner": {"gain": math.nan}}, "inner.gain", "finite")
    reject({"name": "a", "inner": {"steps": 2.0}}, "inner.steps", "expected an integer", "2.0")


def test_bool_is_not_a_number():
    reject({"name": "a", "inner": {"steps": True}}, "inner.steps", "expected an integer", "True")
    reject({"name": "a", "inner": {"gain": False}}, "inner.gain", "expected a number", "False")


def test_out_of_range():
    reject({"name": "a", "inner": {"gain": -0.1}}, "inner.gain", ">= 0.0", "-0.1")
    reject({"name": "a", "inner": {"gain": 10.5}}, "inner.gain", "<= 10.0", "10.5")
    reject({"name": "a", "inner": {"steps": 0}}, "inner.steps", "> 0", "0")
    reject({"name": "a", "inner": {"steps": 100}}, "inner.steps", "< 100", "100")
    reject({"name": "a", "items": [{}, {"gain": 11}]}, "items[1].gain", "<= 10.0")
    reject({"name": "a", "limit": -1.0}, "limit", ">= 0.0")
    # the bounds themselves are allowed where inclusive
    assert from_mapping(Inner, {"gain": 0.0, "steps": 99}).gain == 0.0
    assert from_mapping(Inner, {"gain": 10.0}).gain == 10.0


def test_literal():
    reject({"name": "a", "mode": "medium"}, "mode", "expected one of", "'fast'", "'slow'", "'medium'")
    assert from_mapping(Outer, {"name": "a", "mode": "slow"}).mode == "slow"
    with pytest.raises(SettingsError) as exc:
        from_mapping(PlannerSettings, {"mode": "offline"}, source="planner.yaml")
    assert str(exc.value).startswith("planner.yaml: mode: expected one of ['pregenerated', 'realtime']")


def test_not_a_mapping():
    with pytest.raises(SettingsError) as exc:
        from_mapping(Outer, ["name"], source=SRC)
    assert str(exc.value).startswith(f"{SRC}: <root>: expected a mapping")


def test_nested_planner_settings():
    s = from_mapping(PlannerSettings, {"mode": "realtime", "speed": {"junction_mps": 5, "default_mps": 7}}, source="p")
    assert s == PlannerSettings(mode="realtime", speed=SpeedProfile(default_mps=7.0, junction_mps=5.0))
    assert s.speed.speeds() == (7.0, 5.0, 7.0)
    with pytest.raises(SettingsError) as exc:
        from_mapping(PlannerSettings, {"speed": {"junction_mps": 31.0}}, source="p")
    assert exc.value.key == "speed.junction_mps" and "<= 30.0" in str(exc.value)
    with pytest.raises(SettingsError) as exc:
        from_mapping(PlannerSettings, {"point_spacing_m": 0.005}, source="p")
    assert exc.value.key == "point_spacing_m" and "> 0.005" in str(exc.value)


@pytest.mark.parametrize(
    "settings",
    [
        PlannerSettings(),
        PlannerSettings(
            mode="realtime",
            point_spacing_m=0.25,
            lead_in_m=12.0,
            lead_out_m=0.0,
            speed=SpeedProfile(default_mps=6.0, entry_mps=4.0, junction_mps=3.0, exit_mps=None),
        ),
    ],
)
def test_to_mapping_round_trip(settings):
    plain = to_mapping(settings)
    assert plain["speed"]["default_mps"] == settings.speed.default_mps
    # YAML-ready: plain types only, and back to an equal object through a YAML text
    text = yaml.safe_dump(plain)
    assert from_mapping(PlannerSettings, yaml.safe_load(text), source="round-trip") == settings
    assert from_mapping(PlannerSettings, plain) == settings


def test_to_mapping_of_nested_containers():
    o = from_mapping(Outer, {"name": "a", "items": [{"gain": 2.0}], "table": {"k": 1.5}, "pair": [3, 4]})
    plain = to_mapping(o)
    assert plain["items"] == [{"gain": 2.0, "steps": 3}]
    assert plain["table"] == {"k": 1.5} and type(plain["table"]) is dict
    assert plain["pair"] == [3.0, 4.0]
    assert from_mapping(Outer, yaml.safe_load(yaml.safe_dump(plain))) == o


def test_scenario_spec_round_trip(crossroad):
    from idc_planning.scenario import ScenarioSpec

    plain = to_mapping(crossroad.spec)
    again = from_mapping(ScenarioSpec, yaml.safe_load(yaml.safe_dump(plain)), source="rt")
    assert to_mapping(again) == plain


def test_describe():
    d = describe(Inner)
    assert d["gain"]["default"] == 1.0 and d["gain"]["ge"] == 0.0 and d["gain"]["le"] == 10.0
    assert d["gain"]["doc"] == "a gain [-]"
    assert d["steps"]["type"] is int and d["steps"]["gt"] == 0


def test_setting_rejects_mutable_defaults():
    with pytest.raises(TypeError):
        setting([1, 2])


def test_load_yaml(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("a: 1\nb: [x, y]\n")
    assert load_yaml(good) == {"a": 1, "b": ["x", "y"]}
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: 1\nb: [x, y\nc: 2\n")
    with pytest.raises(SettingsError) as exc:
        load_yaml(bad)
    assert str(exc.value).startswith(f"{bad}: line ")
    assert "invalid YAML" in str(exc.value)


def test_tracker_parameter_file_holds_the_tracker_defaults_and_bad_keys_are_named(tmp_path):
    from idc_control.tracker import TrackerSettings, load_tracker_settings
    from idc_planning.resources import config_dir
    from idc_planning.settings import SettingsError

    # the car's parameter file and the built-in defaults (evaluation, training) describe the same tracker
    assert load_tracker_settings(config_dir() / "tracker.yaml") == TrackerSettings()
    f = tmp_path / "t.yaml"
    f.write_text("tracker:\n  ros__parameters:\n    task: right\n    shield:\n      steps: 7\n")
    assert load_tracker_settings(f).shield.steps == 7
    f.write_text("tracker:\n  ros__parameters:\n    shield:\n      stepz: 10\n")
    with pytest.raises(SettingsError, match=r"t\.yaml.*shield\.stepz.*unknown key"):
        load_tracker_settings(f)


def test_resume_keeps_the_runs_own_settings_and_options_still_override_them(tmp_path):
    """``train --resume`` without ``--config`` used to fall back to the preset's settings (a resumed
    continuation silently lost its learning rates and iteration count)."""
    from idc_training.cli import build_parser, train_config
    from idc_training.config import make_config

    run = make_config("quick", {"batch_size": 96, "critic_lr": [0.0, 0.0], "iterations": 5000})
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(to_mapping(run), sort_keys=False))
    parse = build_parser().parse_args
    base = ["train", "--task", "left", "--out", str(tmp_path)]
    assert train_config(parse(base + ["--resume"])) == run
    assert train_config(parse(base)).batch_size == make_config("quick").batch_size  # a new run: the preset
    more = train_config(parse(base + ["--resume", "--iterations", "9000"]))
    assert (more.iterations, more.batch_size) == (9000, 96)
    over = tmp_path / "over.yaml"
    over.write_text("batch_size: 128\n")
    assert train_config(parse(base + ["--resume", "--config", str(over)])).batch_size == 128
    with pytest.raises(SystemExit, match="started with preset 'quick'"):
        train_config(parse(base + ["--resume", "--preset", "paper"]))
