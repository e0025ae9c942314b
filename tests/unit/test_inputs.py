"""Input hygiene of the tracker core (idc_control.inputs): a bad field never hides a vehicle, wrong types are
refused with a clear error, unknown lights are red, headings are normalized, an overlapping vehicle stops."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idc_control.inputs import TrackMemory, all_valid, check_vehicles, clean_lights, clean_vehicles
from idc_control.situation import VehicleArrays, vehicle_fields
from idc_control.tracker import load_tracker, load_tracker_settings
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))
LANE_X = 1.875  # the left turn's entry lane centre [m]
NORTH = math.pi / 2


@pytest.fixture(scope="module")
def tracker():
    tr = load_tracker(
        resolve_config("models/left.pt"), SC, "left", load_tracker_settings(resolve_config("tracker.yaml"))
    )
    tr.set_candidates(pregenerated_paths(SC, "left"))
    return tr


def _one(y, speed, heading=NORTH, x=LANE_X, route="dl"):
    return VehicleArrays(
        np.array([x]),
        np.array([y]),
        np.array([heading]),
        np.array([speed]),
        np.array([SC.routes[route].index]),
        ids=["threat"],
    )


def _green(tr):
    return {tr.ctx.signal_group: "green"}


def test_wrong_types_and_shapes_are_refused_naming_the_field():
    good = _one(-40.0, 0.0)
    with pytest.raises(ValueError, match=r"vehicles\.y: 2 values, vehicles\.x has 1"):
        check_vehicles(VehicleArrays(good.x, np.zeros(2), good.heading, good.speed, good.route))
    with pytest.raises(TypeError, match=r"vehicles\.speed: expected numbers"):
        check_vehicles(VehicleArrays(good.x, good.y, good.heading, np.array(["fast"]), good.route))
    with pytest.raises(TypeError, match="expected VehicleArrays"):
        check_vehicles({"x": [1.0]})
    with pytest.raises(TypeError, match="lights: expected a mapping"):
        clean_lights(["green"], {})


def test_tracker_refuses_wrong_types_with_one_clear_error(tracker):
    ego = np.array([LANE_X, -60.0, 5.0, 0.0, NORTH, 0.0])
    with pytest.raises(TypeError, match="ego: expected 6 numbers"):
        tracker.step(["a"] * 6, VehicleArrays.empty(), _green(tracker))
    with pytest.raises(TypeError, match="ego: expected 6 numbers"):  # numbers as strings are no state either
        tracker.step([str(v) for v in ego], VehicleArrays.empty(), _green(tracker))
    bad = _one(-40.0, 0.0)
    with pytest.raises(ValueError, match=r"vehicles\.heading"):
        tracker.step(ego, VehicleArrays(bad.x, bad.y, np.zeros(3), bad.speed, bad.route), _green(tracker))


def test_a_track_with_a_nan_speed_is_kept_as_a_standing_vehicle():
    counts: dict = {}
    v = VehicleArrays(
        np.array([1.0, 2.0, np.nan]),
        np.array([3.0, 4.0, 5.0]),
        np.array([0.1, np.nan, 0.0]),
        np.array([np.nan, 5.0, 1.0]),
        np.array([0, 0, 0]),
    )
    out = clean_vehicles(v, 0.7, 2000.0, 4, counts)
    assert len(out) == 2  # the one without a position cannot be placed
    assert out.speed[0] == 0.0 and out.heading[1] == 0.7  # standing; heading unknown -> the ego's
    assert counts == {"no_position": 1, "bad_speed": 1, "bad_heading": 1}


def test_the_tracker_brakes_for_a_standing_car_whose_speed_is_nan(tracker):
    """The track's speed is NaN, its position known: it must stop the ego as a standing car would."""

    def drive(speed):
        tracker.reset()
        ego = np.array([LANE_X, -70.0, 8.0, 0.0, NORTH, 0.0])
        from idc_control.vehicle import ego_step

        for _ in range(150):
            d = tracker.step(ego, _one(-45.0, speed), _green(tracker))
            ego = np.asarray(ego_step(ego, d.command, tracker.ctx.vehicle), float)
        return ego, d

    before = dict(tracker.input_counts)
    ego, d = drive(math.nan)
    assert ego[2] < 0.05 and ego[1] < -45.0 - 4.8, ego  # stopped behind it (centres more than a car apart)
    assert d.input_events == {"bad_speed": 1, "speed_from_track": 1}  # estimated from its (no) motion: 0
    assert tracker.input_counts["bad_speed"] - before.get("bad_speed", 0) == 150
    reference, _ = drive(0.0)
    assert abs(reference[1] - ego[1]) < 0.5  # as for a car known to stand


def test_an_unknown_light_value_reads_as_red(tracker):
    counts: dict = {}
    assert clean_lights({"ns": "blinking", "ew": "green"}, counts) == {"ns": "red", "ew": "green"}
    assert counts == {"unknown_light": 1}
    ego = np.array([LANE_X, -40.0, 6.0, 0.0, NORTH, 0.0])
    tracker.reset()
    d_bad = tracker.step(ego, VehicleArrays.empty(), {tracker.ctx.signal_group: "off"})
    tracker.reset()
    d_red = tracker.step(ego, VehicleArrays.empty(), {tracker.ctx.signal_group: "red"})
    np.testing.assert_array_equal(d_bad.command, d_red.command)
    assert d_bad.input_events == {"unknown_light": 1}


@pytest.mark.parametrize("turns", [1, -3, 159154943])  # 159154943 * 2 pi ~ 1e9 rad
def test_headings_are_normalized(tracker, turns):
    ego = np.array([LANE_X, -50.0, 5.0, 0.0, NORTH, 0.0])
    car = _one(-35.0, 2.0)
    tracker.reset()
    ref = tracker.step(ego, car, _green(tracker))
    shifted_ego = ego.copy()
    shifted_ego[4] += 2 * math.pi * turns
    shifted_car = _one(-35.0, 2.0, heading=NORTH + 2 * math.pi * turns)
    tracker.reset()
    d = tracker.step(shifted_ego, shifted_car, _green(tracker))
    np.testing.assert_allclose(d.command, ref.command, atol=1e-6 if abs(turns) < 10 else 1e-4)
    assert d.input_events.get("heading_wrapped") == 1 and d.input_events.get("ego_heading_wrapped") == 1


def test_a_vehicle_on_top_of_the_ego_gives_the_emergency_stop(tracker):
    tracker.reset()
    ego = np.array([LANE_X, -50.0, 5.0, 0.0, NORTH, 0.0])
    d = tracker.step(ego, _one(-49.0, 3.0), _green(tracker))
    assert d.shield_status == "stop" and d.command[1] == tracker.ctx.vehicle.a_min
    assert "threat" in d.stop_reason and d.input_events == {"overlap": 1}


def test_a_non_finite_route_index_reads_as_unknown_without_warnings(tracker):
    import warnings

    v = _one(-30.0, 3.0)
    v = VehicleArrays(v.x, v.y, v.heading, v.speed, np.array([np.nan]))
    tracker.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = tracker.step(np.array([LANE_X, -50.0, 5.0, 0.0, NORTH, 0.0]), v, _green(tracker))
    assert np.isfinite(d.command).all()


def test_valid_input_takes_the_fast_path_and_is_not_copied(tracker):
    v = _one(-30.0, 3.0)
    counts: dict = {}
    lights = _green(tracker)
    assert clean_lights(lights, counts) is lights and not counts
    tracker.reset()
    d = tracker.step(np.array([LANE_X, -50.0, 5.0, 0.0, NORTH, 0.0]), v, lights)
    assert d.input_events == {}


def test_a_vanished_track_is_held_for_a_while_moved_on_at_its_speed():
    memory = TrackMemory(0.3, 0.1)
    counts: dict = {}
    memory(_one(-40.0, 5.0), counts)
    for k in range(1, 4):  # held three cycles, 0.5 m further each
        held = memory(VehicleArrays.empty(), counts)
        assert held.ids == ["threat"] and held.y[0] == pytest.approx(-40.0 + 0.5 * k)
    assert len(memory(VehicleArrays.empty(), counts)) == 0  # then gone
    assert counts == {"held": 3}
    memory(_one(-40.0, 5.0), counts)
    no_ids = VehicleArrays(np.array([10.0]), np.array([0.0]), np.array([0.0]), np.array([1.0]), np.array([0]))
    assert memory(no_ids, counts) is no_ids  # tracks without ids cannot be matched: nothing held
    assert len(memory(_one(-30.0, 1.0), counts)) == 1


def test_a_standing_car_that_drops_out_of_the_input_is_still_braked_for(tracker):
    from idc_control.vehicle import ego_step

    def drive(drop_every):
        tracker.reset()
        ego = np.array([LANE_X, -70.0, 8.0, 0.0, NORTH, 0.0])
        for k in range(150):
            car = VehicleArrays.empty() if drop_every and k % drop_every == 0 else _one(-45.0, 0.0)
            d = tracker.step(ego, car, _green(tracker))
            ego = np.asarray(ego_step(ego, d.command, tracker.ctx.vehicle), float)
        return ego

    steady, dropping = drive(0), drive(4)
    assert dropping[2] < 0.05 and dropping[1] < -45.0 - 4.8
    assert abs(dropping[1] - steady[1]) < 0.5


def test_a_moving_track_with_a_nan_speed_gets_the_speed_of_its_motion():
    """A car whose speed field is NaN (its position known) moved 0.8 m along its heading since the last cycle:
    8 m/s, not a standing car; with a NaN heading too, the direction of its motion; a new id: standing."""
    last = VehicleArrays(
        np.array([10.0, 0.0]),
        np.array([0.0, 5.0]),
        np.array([math.pi, 0.0]),
        np.array([8.0, 3.0]),
        np.array([0, 0]),
        ids=["a", "b"],
    )
    now = VehicleArrays(
        np.array([9.2, 0.0, 50.0]),
        np.array([0.0, 5.6, 0.0]),
        np.array([math.pi, np.nan, 0.0]),
        np.array([np.nan, np.nan, np.nan]),
        np.array([0, 0, 0]),
        ids=["a", "b", "c"],
    )
    counts: dict = {}
    out = clean_vehicles(now, 0.3, 2000.0, 4, counts, last, 0.1)
    np.testing.assert_allclose(out.speed, [8.0, 6.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.heading[1], math.pi / 2, atol=1e-9)  # moved north
    assert counts == {"bad_speed": 3, "bad_heading": 1, "speed_from_track": 2}
    # without the last cycle: standing, the ego's heading
    out = clean_vehicles(now, 0.3, 2000.0, 4, {})
    assert out.speed.tolist() == [0.0, 0.0, 0.0] and out.heading[1] == 0.3


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0.0, 1e4, -3e3, math.nan, math.inf, 5.0]), st.integers(0, 3)), max_size=6))
def test_compiled_validity_check_agrees_with_the_input_rules(bad):
    """The allocation-free fast path says "valid" exactly when no input rule of idc_control.inputs applies."""
    n = 6
    f = [np.full(n, 1.0) for _ in range(4)]  # x, y, speed, heading
    for value, field in bad:
        f[field][len(bad) % n] = value
    v = VehicleArrays(f[0], f[1], f[3], f[2], np.zeros(n, dtype=np.int64))
    counts: dict = {}
    clean_vehicles(v, 0.0, 2000.0, 4, counts)
    assert all_valid(*vehicle_fields(v), 4, 2000.0) == (not counts)
