"""``python -m idc_control.fuzz``: a small campaign finds nothing on the shipped tracker and gate, and every
counter counts a known-bad case fed to it."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from idc_bridge.command_gate import GateSettings
from idc_control import fuzz
from idc_control.bench import record_states
from idc_control.situation import VehicleArrays
from idc_control.tracker import load_tracker
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import config_dir, resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))


@pytest.fixture(scope="module")
def tracker():
    tr = load_tracker(config_dir() / "models" / "left.pt", SC, "left")
    tr.set_candidates(pregenerated_paths(SC, "left"))
    return tr


@pytest.fixture(scope="module")
def states(tracker):
    """SUMO states recorded as the bench records them."""
    out = record_states(tracker, 120, seed=3, progress=False)
    tracker.reset()
    tracker.set_candidates(tracker.paths)
    return out


def test_small_tracker_campaign_finds_nothing_and_covers_every_kind(tracker, states):
    camp = fuzz.fuzz_tracker(tracker, states, 300, seed=1, progress=False)
    out = camp.summary(1.0)
    assert out["cases"] == 300
    assert out["escaped"] == {} and out["bad_refusals"] == {}
    assert out["non_finite_commands"] == 0 and out["out_of_limit_commands"] == 0
    assert out["findings"] == 0, out["first_findings"]
    assert set(out["by_kind"]) == set(fuzz.KINDS)
    assert sum(out["refused"].values()) > 0  # wrong types are refused, not silently driven on
    assert set(out["refused"]) <= {"ValueError", "TypeError"}
    assert out["gc_inside_cycles"] == 0
    assert 0 < out["cycle_ms"]["p50"] <= out["cycle_ms"]["p99"] <= out["cycle_ms"]["max"]
    assert 0 < out["cycle_cpu_ms"]["p50"] <= out["cycle_cpu_ms"]["max"]
    assert set(out["cycle_ms_by_kind"]) == set(fuzz.KINDS)


def test_small_gate_campaign_keeps_limits_and_rates():
    camp = fuzz.fuzz_gate(3000, seed=2, progress=False)
    out = camp.summary(1.0)
    assert out["escaped"] == {} and out["bad_refusals"] == {}
    assert out["non_finite_commands"] == 0 and out["out_of_limit_commands"] == 0
    assert out["rate_violations"] == 0
    assert set(out["by_kind"]) == set(fuzz.KINDS)


def test_gate_never_engages_on_a_value_that_is_not_a_bool():
    out = fuzz.fuzz_gate(3000, seed=2, progress=False).summary(1.0)
    assert out["engaged_by_non_bool"] == 0, [f for f in out["first_findings"] if "non-bool" in f["problem"]]


def test_command_problem_names_what_is_wrong():
    lim = fuzz.Limits(0.4, -3.0, 1.5)
    assert fuzz.command_problem([0.4, -3.0], lim) is None
    assert fuzz.command_problem([math.nan, 0.0], lim) == "non_finite"
    assert fuzz.command_problem([0.0, math.inf], lim) == "non_finite"
    assert fuzz.command_problem([0.41, 0.0], lim) == "out_of_limits"
    assert fuzz.command_problem([0.0, -3.01], lim) == "out_of_limits"
    assert fuzz.command_problem([0.0, 1.6], lim) == "out_of_limits"
    assert fuzz.command_problem([0.0, 0.0, 0.0], lim) == "out_of_limits"
    assert fuzz.command_problem("fast", lim) == "out_of_limits"


def test_counters_count_known_bad_cases(tracker, states):
    ego, v, lights = states[10]
    camp = fuzz.Campaign("tracker", fuzz.Limits.of_vehicle(tracker.ctx.vehicle))
    # fields of different lengths, but labelled well typed: what the tracker raises has escaped
    bad = VehicleArrays(np.append(v.x, 1.0), v.y, v.heading, v.speed, v.route)
    assert fuzz.run_tracker_case(tracker, fuzz.Case("random", "mislabelled", (ego, bad, lights)), camp, 7) == "escaped"
    # the same input labelled malformed: a clear refusal
    assert (
        fuzz.run_tracker_case(tracker, fuzz.Case("malformed", "lengths", (ego, bad, lights), False), camp, 8)
        == "refused"
    )
    # a refusal of the wrong type or without a message is a finding
    assert camp.record(9, fuzz.Case("malformed", "x", (), False), error=RuntimeError("boom")) == "bad_refusal"
    assert camp.record(10, fuzz.Case("malformed", "x", (), False), error=ValueError("")) == "bad_refusal"
    assert camp.escaped == {"ValueError": 1} and camp.refused == {"ValueError": 1}
    assert camp.bad_refusals == {"RuntimeError": 1, "ValueError": 1}
    assert [f["case"] for f in camp.findings] == [7, 9, 10]
    assert camp.findings_count == 3
    # limits checked that no command of this vehicle (a_max 1.5 m/s^2) can keep: counted, not accepted
    tight = fuzz.Campaign("tracker", fuzz.Limits(0.4, 5.0, 6.0))
    outcome = fuzz.run_tracker_case(tracker, fuzz.Case("realistic", "as recorded", (ego, v, lights)), tight)
    assert outcome == "out_of_limits" and tight.out_of_limit_commands == 1 and tight.findings_count == 1


def test_gate_rate_checker_counts_a_gate_faster_than_its_limits():
    checked = GateSettings(max_angle_rate_rps=0.05, max_jerk_mps3=0.5)
    out = fuzz.fuzz_gate(500, seed=4, progress=False, settings=checked, gate_settings=GateSettings()).summary(1.0)
    assert out["rate_violations"] > 0 and out["findings"] >= out["rate_violations"]


_finite = st.floats(-1e3, 1e3, allow_nan=False)
_any = st.floats(allow_nan=True, allow_infinity=True)


@hsettings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(0, 6), data=st.data())
def test_well_typed_vehicles_never_raise_and_the_command_keeps_the_limits(tracker, states, n, data):
    ego = np.asarray(states[data.draw(st.integers(0, len(states) - 1))][0], float)
    arrays = [np.array(data.draw(st.lists(st.one_of(_finite, _any), min_size=n, max_size=n)), float) for _ in range(4)]
    route = np.array(data.draw(st.lists(st.integers(-3, 20), min_size=n, max_size=n)), np.int64)
    lights = {g.id: data.draw(st.sampled_from(("red", "yellow", "green", "blue", ""))) for g in SC.spec.signals.groups}
    d = tracker.step(ego, VehicleArrays(*arrays, route), lights)
    assert fuzz.command_problem(d.command, fuzz.Limits.of_vehicle(tracker.ctx.vehicle)) is None


def test_command_writes_json_and_exits_by_its_findings(tmp_path):
    path = tmp_path / "fuzz.json"
    rc = fuzz.main(["--target", "gate", "--cases", "400", "--seed", "5", "--json", str(path), "--no-progress"])
    out = json.loads(path.read_text())
    assert out["gate"]["cases"] == 400 and out["seed"] == 5
    assert rc == (1 if out["findings"] else 0)
    assert out["findings"] == out["gate"]["findings"]
