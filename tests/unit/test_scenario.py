"""Scenario model: the shipped files, derived geometry (paper Table II), signal plan, validation messages."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from conftest import SCENARIO_DIR, SCENARIO_NAMES
from idc_planning.resources import resolve_config
from idc_planning.scenario import ScenarioError, load_scenario, scenario_from_mapping, wrap_angle
from idc_planning.settings import SettingsError

CROSSROAD_YAML = SCENARIO_DIR / "crossroad.yaml"


def crossroad_data() -> dict:
    """A fresh, unshared plain copy of crossroad.yaml (YAML anchors share lists; JSON round trip unshares)."""
    return json.loads(json.dumps(yaml.safe_load(CROSSROAD_YAML.read_text())))


def write(tmp_path, data, name="broken.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def assert_error(excinfo, path, key, *expected):
    """The message names the file, the dotted key and what was expected."""
    msg = str(excinfo.value)
    assert str(path) in msg, msg
    assert excinfo.value.source == str(path)
    assert excinfo.value.key == key, msg
    assert f": {key}: " in msg, msg
    for text in expected:
        assert text in msg, msg


# ------------------------------------------------------------------------------------ shipped files


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_shipped_scenarios_load(name):
    by_name = load_scenario(resolve_config(name))
    by_path = load_scenario(SCENARIO_DIR / f"{name}.yaml")
    assert by_name.name == by_path.name == name
    assert set(by_name.task_names) == {"left", "straight", "right"}
    assert by_name.geometry_hash == by_path.geometry_hash
    for task in by_name.task_names:
        route = by_name.task_route(task)
        assert route.movement == task
        spec = by_name.task(task)
        assert spec.entry_lane in route.entry_lanes
        assert set(spec.exit_lanes) <= set(route.exit_lanes)


def test_crossroad_routes(crossroad):
    assert len(crossroad.routes) == 12
    assert sorted(crossroad.routes) == sorted(a + b for a in "drul" for b in "drul" if a != b)
    assert [r.index for r in crossroad.routes.values()] == list(range(12))
    dl = crossroad.routes["dl"]
    assert (dl.from_arm, dl.to_arm, dl.movement) == ("south", "west", "left")
    assert dl.entry_lanes == ("south_in_0",)
    assert dl.exit_lanes == ("west_out_0", "west_out_1", "west_out_2")
    assert crossroad.routes["du"].to_arm == "north"
    assert crossroad.routes["dr"].to_arm == "east"
    assert crossroad.routes["ud"].to_arm == "south"


def test_crossroad_south_lanes(crossroad):
    for i, x in enumerate((1.875, 5.625, 9.375)):
        lane = crossroad.lanes[f"south_in_{i}"]
        assert lane.inbound
        np.testing.assert_allclose(lane.end, [x, -25.0], atol=1e-12)  # on the stop line
        np.testing.assert_allclose(lane.start, [x, -125.0], atol=1e-12)
        assert lane.heading == pytest.approx(math.pi / 2, abs=1e-12)  # drives north
        assert lane.width_m == 3.75
        out = crossroad.lanes[f"south_out_{i}"]
        np.testing.assert_allclose(out.start, [-x, -25.0], atol=1e-12)
        assert out.heading == pytest.approx(-math.pi / 2, abs=1e-12)
    assert crossroad.lanes["south_in_0"].movements == ("left",)
    # West exit lanes: from the stop line x=-25 westwards, lane 0 next to the median (y = 1.875).
    west0 = crossroad.lanes["west_out_0"]
    np.testing.assert_allclose(west0.start, [-25.0, 1.875], atol=1e-12)
    assert abs(wrap_angle(west0.heading - math.pi)) < 1e-12


def test_turn_radii_reproduce_table_ii(crossroad):
    assert crossroad.turn_radius_m("dl") == pytest.approx(26.875, abs=1e-9)
    assert crossroad.turn_radius_m("dr") == pytest.approx(15.625, abs=1e-9)
    assert crossroad.turn_radius_m("du") == math.inf
    # Symmetric intersection: every left / right turn has the same radius.
    for code, route in crossroad.routes.items():
        expected = {"left": 26.875, "right": 15.625, "straight": math.inf}[route.movement]
        assert crossroad.turn_radius_m(code) == pytest.approx(expected, abs=1e-9), code


def test_signal_state_cycles(crossroad):
    assert crossroad.cycle_s == 60.0
    assert crossroad.signal_state(0.0) == {"ns": "green", "ew": "red", "right": "green"}
    assert crossroad.signal_state(27.0)["ns"] == "yellow"
    assert crossroad.signal_state(40.0) == {"ns": "red", "ew": "green", "right": "green"}
    assert crossroad.signal_state(57.0)["ew"] == "yellow"
    for t in (0.0, 27.0, 40.0, 57.0):
        assert crossroad.signal_state(t + 60.0) == crossroad.signal_state(t)
        assert crossroad.signal_state(t + 600.0) == crossroad.signal_state(t)
    # phase boundaries: a phase starts at its begin time
    assert crossroad.signal_state(25.0)["ns"] == "yellow"
    assert crossroad.signal_state(30.0)["ew"] == "green"
    assert crossroad.signal_group_of("south", "left") == "ns"
    assert crossroad.signal_group_of("east", "straight") == "ew"
    assert crossroad.signal_group_of("west", "right") == "right"


def test_signal_offset_shifts_the_plan(tmp_path):
    data = crossroad_data()
    data["signals"]["offset_s"] = 30.0
    sc = load_scenario(write(tmp_path, data, "offset.yaml"))
    assert sc.signal_state(0.0)["ew"] == "green"
    assert sc.signal_state(30.0)["ns"] == "green"


def test_geometry_hash_follows_geometry_only(tmp_path, crossroad):
    data = crossroad_data()
    data["traffic"]["veh_per_hour_per_lane"] = 100.0
    assert load_scenario(write(tmp_path, data, "a.yaml")).geometry_hash == crossroad.geometry_hash
    data["tasks"]["left"]["control_distance_m"] = 12.0
    b = load_scenario(write(tmp_path, data, "b.yaml"))
    assert b.geometry_hash != crossroad.geometry_hash
    # a task's checkpoints follow its own definition: the others' models stay valid
    assert b.task_geometry_hash("left") != crossroad.task_geometry_hash("left")
    assert b.task_geometry_hash("straight") == crossroad.task_geometry_hash("straight")
    data["tasks"]["left"]["yield_to"] = []  # a traffic rule, checked separately
    assert load_scenario(write(tmp_path, data, "c.yaml")).task_geometry_hash("left") == b.task_geometry_hash("left")
    data["arms"][0]["length_m"] = data["arms"][0]["length_m"] + 10.0
    assert load_scenario(write(tmp_path, data, "d.yaml")).task_geometry_hash(
        "straight"
    ) != crossroad.task_geometry_hash("straight")


def test_in_junction(crossroad):
    pts = np.array([[0.0, 0.0], [24.9, -24.9], [1.875, -30.0], [-30.0, 1.875]])
    assert crossroad.in_junction(pts).tolist() == [True, True, False, False]


# --------------------------------------------------------------------------------------- validation


def test_missing_key(tmp_path):
    data = crossroad_data()
    del data["tasks"]["left"]["entry_lane"]
    path = write(tmp_path, data)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.left.entry_lane", "missing key", "str")


def test_mistyped_value(tmp_path):
    data = crossroad_data()
    data["arms"][1]["lanes_in"][2]["width_m"] = "wide"
    path = write(tmp_path, data)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    assert_error(exc, path, "arms[1].lanes_in[2].width_m", "expected a number", "'wide'")


def test_out_of_range_value(tmp_path):
    data = crossroad_data()
    data["arms"][0]["lanes_out"][0]["width_m"] = 1.0
    path = write(tmp_path, data)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    assert_error(exc, path, "arms[0].lanes_out[0].width_m", "> 1.5", "1.0")


def test_unknown_key(tmp_path):
    data = crossroad_data()
    data["tasks"]["right"]["speed_limit"] = 5
    path = write(tmp_path, data)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.right.speed_limit", "unknown key", "entry_lane", "exit_lanes")


def test_bad_literal_movement(tmp_path):
    data = crossroad_data()
    data["arms"][0]["lanes_in"][0]["movements"] = ["u-turn"]
    path = write(tmp_path, data)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    assert_error(exc, path, "arms[0].lanes_in[0].movements[0]", "expected one of", "'left'", "'u-turn'")


def test_lane_leading_nowhere(tmp_path):
    """A T-junction without the west arm: south's left lane has no arm to turn into."""
    data = crossroad_data()
    data["arms"] = [a for a in data["arms"] if a["id"] != "west"]
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "arms[0].lanes_in[0].movements", "leads nowhere", "left of south")


def test_lane_into_arm_without_outbound_lanes(tmp_path):
    data = crossroad_data()
    data["arms"][3]["lanes_out"] = []  # west: inbound only
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "arms[0].lanes_in[0].movements", "leads nowhere", "west")


def test_task_with_unknown_lane(tmp_path):
    data = crossroad_data()
    data["tasks"]["left"]["entry_lane"] = "south_in_7"
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.left.entry_lane", "'south_in_7'", "expected one of", "south_in_0")


def test_task_entry_on_an_outbound_lane(tmp_path):
    data = crossroad_data()
    data["tasks"]["left"]["entry_lane"] = "south_out_0"
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.left.entry_lane", "inbound lane", "'south_out_0'")


def test_exit_lane_not_reachable(tmp_path):
    data = crossroad_data()
    data["tasks"]["left"]["exit_lanes"] = ["west_out_0", "north_out_0"]  # south_in_0 only turns left
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.left.exit_lanes", "north_out_0 is not reachable from south_in_0")


def test_unknown_exit_lane(tmp_path):
    data = crossroad_data()
    data["tasks"]["left"]["exit_lanes"] = ["west_out_9"]
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.left.exit_lanes", "'west_out_9'", "west_out_0")


def test_unknown_interested_route(tmp_path):
    data = crossroad_data()
    data["tasks"]["straight"]["interested"][1]["route"] = "dd"
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "tasks.straight.interested[1].route", "'dd'", "dl")


def test_movement_without_signal_group(tmp_path):
    data = crossroad_data()
    data["signals"]["groups"][2]["movements"].remove("east.right")
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "signals.groups", "east.right")


def test_phase_missing_a_group_state(tmp_path):
    data = crossroad_data()
    del data["signals"]["plan"][1]["states"]["right"]
    path = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert_error(exc, path, "signals.plan[1].states", "expected a state for exactly")


def test_yaml_syntax_error(tmp_path):
    path = tmp_path / "syntax.yaml"
    text = CROSSROAD_YAML.read_text().replace(
        "junction: {x_range_m: [-25.0, 25.0]", "junction: {x_range_m: [-25.0, 25.0"
    )
    path.write_text(text)
    with pytest.raises(SettingsError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert str(path) in msg and "invalid YAML" in msg, msg
    line = next(i + 1 for i, ln in enumerate(text.splitlines()) if ln.startswith("junction:"))
    # the parser reports the line where it noticed the problem: at or shortly after the broken one
    reported = int(exc.value.key.removeprefix("line "))
    assert line <= reported <= line + 3, msg


def test_empty_file_and_missing_file(tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(SettingsError) as exc:
        load_scenario(empty)
    assert str(empty) in str(exc.value) and "expected a mapping" in str(exc.value)
    missing = tmp_path / "nope.yaml"
    with pytest.raises(SettingsError) as exc:
        load_scenario(missing)
    assert str(missing) in str(exc.value) and "cannot read" in str(exc.value)


def test_scenario_from_mapping_names_its_source():
    data = crossroad_data()
    data["tasks"]["left"]["control_distance_m"] = -1.0
    with pytest.raises(SettingsError) as exc:
        scenario_from_mapping(data, source="generated:test")
    assert str(exc.value).startswith("generated:test: tasks.left.control_distance_m: ")
    assert "> 0.0" in str(exc.value)
    assert scenario_from_mapping(crossroad_data()).name == "crossroad"


def test_unknown_task_message(crossroad):
    with pytest.raises(KeyError) as exc:
        crossroad.task("u-turn")
    msg = exc.value.args[0]
    assert crossroad.source in msg and "'u-turn'" in msg and "left" in msg


@pytest.mark.parametrize(
    "a, expected",
    [
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (0.0, 0.0),
        (6.0, 6.0 - 2 * math.pi),
        (-6.0, 2 * math.pi - 6.0),
    ],
)
def test_wrap_angle(a, expected):
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)
    assert -math.pi < wrap_angle(a) <= math.pi


def test_yield_to_must_name_a_straight_route(repo_root, tmp_path):
    from idc_planning.scenario import ScenarioError, load_scenario
    from idc_planning.settings import SettingsError

    text = (repo_root / "config" / "scenarios" / "crossroad.yaml").read_text()
    assert "yield_to: [ud]" in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("yield_to: [ud]", "yield_to: [ul]"))
    with pytest.raises((ScenarioError, SettingsError), match=r"tasks\.left\.yield_to\[0\].*straight route.*'ul'"):
        load_scenario(bad)
