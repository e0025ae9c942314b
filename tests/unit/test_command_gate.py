"""Command gate: semantics, and limits that hold for any input sequence (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from idc_bridge.command_gate import CommandGate, GateSettings, read_clock_pair

S = GateSettings()
DT = 0.02


def run(gate, t0, t1, cmd=None, engaged=True, every=1, measured=None):
    """Call the gate at 50 Hz from t0 to t1 (exclusive); cmd is sent every ``every`` calls."""
    out, k, t = [], 0, t0
    while t < t1 - 1e-9:
        out.append(gate.update(t, cmd if (cmd is not None and k % every == 0) else None, engaged, measured))
        t = round(t + DT, 9)
        k += 1
    return out, t


def engaged_gate(settings=S):
    g = CommandGate(settings)
    g.update(0.0, None, False)
    return g


def test_follows_command_at_the_rate_limits():
    g = engaged_gate()
    out, t = run(g, DT, 1.0, (0.3, 1.0), every=5)  # 10 Hz commands, 50 Hz gate
    assert all(o.enable and not o.brake_request and o.state == "ENGAGED" for o in out)
    assert out[9].delta == pytest.approx(10 * DT * S.max_angle_rate_rps)  # ramping at 0.5 rad/s
    assert out[-1].delta == pytest.approx(0.3) and out[-1].a == pytest.approx(1.0)
    assert out[4].a == pytest.approx(5 * DT * S.max_jerk_mps3)
    # clipped to the limits
    out, _ = run(g, t, t + 2.0, (9.0, 99.0), every=5)
    assert out[-1].delta == pytest.approx(S.max_front_wheel_angle_rad) and out[-1].a == pytest.approx(S.a_max_mps2)


def test_start_disengaged_needs_an_engage_edge():
    g = CommandGate(S)
    o = g.update(0.0, (0.1, 1.0), True)
    assert not o.enable and o.a == 0.0 and o.reason == "waiting for an engage edge" and o.state_code == 1
    g.update(0.02, None, False)
    o = g.update(0.04, (0.1, 1.0), True)
    assert o.enable and o.state == "ENGAGED"
    g2 = CommandGate(GateSettings(start_disengaged=False))
    assert g2.update(0.0, (0.1, 1.0), True).enable


def test_timeout_brakes_with_steering_held_and_latches():
    g = engaged_gate()
    out, t = run(g, DT, 1.0, (0.2, 1.0), every=5)
    d_held = out[-1].delta
    out, t = run(g, t, t + 1.0)  # commands stop
    stop = [o for o in out if o.brake_request]
    assert stop and "command timeout" in stop[0].reason and stop[0].state_code == 3
    first = out.index(stop[0])
    assert (first - 1) * DT <= S.command_timeout_s + 0.08  # within one command period of the timeout
    assert all(o.enable and o.delta == d_held for o in stop)
    assert stop[-1].a == pytest.approx(-S.brake_decel_mps2)
    assert all(abs(b.a - a.a) <= S.max_jerk_mps3 * DT + 1e-12 for a, b in zip(out, out[1:]))
    # latched: fresh commands do not resume
    out, t = run(g, t, t + 0.2, (0.0, 1.0))
    assert all(o.brake_request for o in out)
    # the driver disengages and engages again: control resumes
    assert not g.update(t, None, False).enable
    out, t = run(g, t + DT, t + 0.2, (0.0, 1.0))
    assert all(o.enable and not o.brake_request for o in out)


def test_no_latch_resumes_and_nonfinite_command_stops():
    g = engaged_gate(GateSettings(latch_stop=False))
    run(g, DT, 0.5, (0.1, 0.5))
    o = g.update(0.5, (math.nan, 0.0), True)
    assert o.brake_request and o.reason == "non-finite command"
    o = g.update(0.52, (0.1, 0.5), True)
    assert o.enable and not o.brake_request


def test_no_first_command_after_engage():
    g = engaged_gate()
    out, _ = run(g, DT, 0.6)
    assert not out[0].brake_request and out[-1].brake_request and out[-1].reason == "no command since engage"


def test_stop_keeps_stronger_braking():
    g = engaged_gate()
    out, t = run(g, DT, 1.5, (0.0, -3.0), every=5)
    assert out[-1].a == pytest.approx(-3.0)
    out, _ = run(g, t, t + 1.0)
    assert out[-1].brake_request and out[-1].a == pytest.approx(-3.0)


def test_disengaged_follows_measured_angle_for_a_bumpless_engage():
    g = CommandGate(S)
    o = g.update(0.0, None, False, measured_delta=0.25)
    assert o.delta == 0.25 and not o.enable
    o = g.update(0.02, (0.0, 0.0), True, measured_delta=0.25)
    assert o.enable and o.delta == pytest.approx(0.25 - S.max_angle_rate_rps * DT)


def test_time_jump_forward_allows_one_step():
    g = engaged_gate()
    run(g, DT, 0.5, (0.0, 0.0))
    o1 = g.update(0.5, (0.4, 1.5), True)
    o3 = g.update(1000.0, (0.4, 1.5), True)  # a jump allows one max_step_s of change
    assert o3.delta - o1.delta == pytest.approx(S.max_angle_rate_rps * S.max_step_s)
    assert not o3.brake_request  # the command arrived at 1000 s itself


def test_gate_time_backwards_or_frozen_stops_latched():
    g = engaged_gate()
    out, t = run(g, DT, 0.5, (0.0, 1.0))
    o = g.update(0.1, (0.0, 1.0), True)  # backwards
    assert o.brake_request and o.state == "STOPPING" and "ran backwards by 0.380 s" in o.reason
    assert o.delta == out[-1].delta
    out, t = run(g, 0.12, 1.5, (0.0, 1.0))  # time runs again, fresh commands: the stop is latched
    assert all(x.brake_request for x in out) and out[-1].a == pytest.approx(-S.brake_decel_mps2)
    assert g.refused["clock_backwards"] == 1
    g2 = engaged_gate()
    run(g2, DT, 0.5, (0.0, 1.0))
    outs = [g2.update(0.5, (0.0, 1.0), True) for _ in range(S.max_frozen_updates + 3)]  # frozen
    assert not outs[S.max_frozen_updates - 3].brake_request and outs[S.max_frozen_updates - 1].brake_request
    assert "frozen" in outs[-1].reason and g2.refused["clock_frozen"] == 1  # counted once per fault
    # the brake still ramps on a frozen clock: fault_step_s per update
    assert outs[-1].a < outs[S.max_frozen_updates - 1].a


def test_node_clock_frozen_backwards_or_jumping_stops():
    for clocks, word in (
        ([100.0] * 30, "frozen"),
        ([100.0 + 0.02 * k for k in range(10)] + [50.0], "backwards"),
        ([100.0 + 0.02 * k for k in range(10)] + [200.0], "jumped"),
    ):
        g = engaged_gate()
        outs = [g.update(DT * (k + 1), (0.0, 1.0), True, clock=c, stamp=c) for k, c in enumerate(clocks)]
        stops = [o for o in outs if o.brake_request]
        assert stops and "node clock" in stops[0].reason and word in stops[0].reason, (word, outs[-1])
        if word == "frozen":  # after clock_freeze_s of the gate's own time
            assert outs.index(stops[0]) == pytest.approx(S.clock_freeze_s / DT, abs=1.5)
        else:
            assert outs.index(stops[0]) == 10


def test_stale_and_future_stamps_refused():
    g = engaged_gate()
    out, t = run(g, DT, 0.3, (0.0, 0.0))
    t0 = 1_766_000_000.0  # the node clock: wall time
    for stamp, kind, words in (
        (0.0, "stale_stamp", "1970"),
        (t0 + t - 3600.0, "stale_stamp", "s old"),
        (t0 + t + 3600.0, "future_stamp", "ahead"),
        (math.nan, "bad_stamp", "finite"),
    ):
        o = g.update(t, (0.3, 1.5), True, clock=t0 + t, stamp=stamp)
        assert o.delta == out[-1].delta and o.a <= out[-1].a, kind  # the command was not followed
        assert g.refused[kind] >= 1 and words in g.last_refusal, (kind, g.last_refusal)
        t = round(t + DT, 9)
    o = g.update(t, (0.3, 1.5), True, clock=t0 + t, stamp=t0 + t - 0.05)  # fresh enough
    assert o.delta > out[-1].delta
    # commands stamped in 1970 only: the gate times out and brakes
    out, t = run(g, t + DT, t + 1.0, None)
    assert out[-1].brake_request


def test_engage_must_be_a_bool():
    for value in ("false", "true", 1, None, 1.0):
        g = engaged_gate()
        o = g.update(0.02, (0.1, 1.0), value)
        assert not o.enable and o.state == "DISENGAGED" and g.refused["engage_type"] == 1, value
        assert "must be a bool" in g.last_refusal and type(value).__name__ in g.last_refusal
    g = engaged_gate()
    assert g.update(0.02, (0.1, 1.0), np.bool_(True)).enable
    # engaged, then a non-bool: disengaged (not a stop: the car is handed back)
    o = g.update(0.04, (0.1, 1.0), "false")
    assert not o.enable and not o.brake_request


# ------------------------------------------------------------------------------------- properties

weird = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2, 2),
    st.just(0.0),
    st.sampled_from([1e308, -1e308, 5e-324]),
)
time_step = st.one_of(
    st.floats(0.0, 0.05), st.floats(-1.0, 1.0), st.sampled_from([math.nan, math.inf, -math.inf, 1e6, -1e6, 0.3, 0.31])
)
engage_value = st.one_of(st.booleans(), st.booleans(), st.sampled_from(["false", "true", 1, 0, None, 1.0]))
step = st.tuples(time_step, st.one_of(st.none(), st.tuples(weird, weird)), engage_value, st.one_of(st.none(), weird))
gate_settings = st.builds(
    GateSettings,
    max_front_wheel_angle_rad=st.floats(0.05, 1.0),
    max_angle_rate_rps=st.floats(0.01, 5.0),
    a_min_mps2=st.floats(-10.0, -2.0),
    a_max_mps2=st.floats(0.1, 10.0),
    max_jerk_mps3=st.floats(0.1, 100.0),
    command_timeout_s=st.floats(0.01, 1.0),
    brake_decel_mps2=st.floats(0.1, 2.0),
    max_step_s=st.floats(0.01, 1.0),
    start_disengaged=st.booleans(),
    latch_stop=st.booleans(),
)


@hsettings(max_examples=300, deadline=None)
@given(gate_settings, st.lists(step, min_size=1, max_size=60))
def test_outputs_finite_and_within_every_limit(s, steps):
    g = CommandGate(s)
    now, t_last = 0.0, None
    prev_d, prev_a = 0.0, 0.0
    for dt_in, cmd, engaged, measured in steps:
        now = dt_in if not math.isfinite(dt_in) else (now + dt_in if math.isfinite(now) else dt_in)
        o = g.update(now, cmd, engaged, measured)
        if math.isfinite(now):
            dt = 0.0 if t_last is None else min(max(now - t_last, 0.0), s.max_step_s)
            t_last = now
        else:
            dt = 0.0
        assert math.isfinite(o.delta) and math.isfinite(o.a)
        assert abs(o.delta) <= s.max_front_wheel_angle_rad
        assert s.a_min_mps2 <= o.a <= s.a_max_mps2
        assert not o.brake_request or o.enable
        if not isinstance(engaged, bool):
            assert not o.enable  # "false", 1, None ... never engage
        if o.enable and o.brake_request:  # a stop for a broken clock still ramps, one fault_step_s per update
            assert abs(o.a - prev_a) <= s.max_jerk_mps3 * max(dt, s.fault_step_s) + 1e-9
            assert abs(o.delta - prev_d) <= s.max_angle_rate_rps * dt + 1e-9
        elif o.enable:
            assert abs(o.delta - prev_d) <= s.max_angle_rate_rps * dt + 1e-9
            assert abs(o.a - prev_a) <= s.max_jerk_mps3 * dt + 1e-9
        else:
            assert o.a == 0.0 and not o.brake_request
        if o.brake_request:
            assert o.delta == prev_d  # steering held
        prev_d, prev_a = o.delta, o.a


stamp_offset = st.one_of(st.floats(0.31, 1e9), st.floats(-1e9, -0.11), st.sampled_from([math.nan, math.inf, -math.inf]))


@hsettings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 0.05), st.one_of(st.none(), st.tuples(weird, weird)), stamp_offset, st.floats(-0.01, 0.05)
        ),
        min_size=1,
        max_size=60,
    )
)
def test_commands_with_bad_stamps_never_move_the_car(steps):
    """Stamped too old, too far ahead or non-finite (whatever the clocks do): the gate never follows them."""
    g = CommandGate(GateSettings(start_disengaged=False))
    now, clock = 0.0, 1000.0
    for dt, cmd, offset, d_clock in steps:
        now, clock = now + dt, clock + d_clock
        o = g.update(now, cmd, True, clock=clock, stamp=clock - offset)
        assert o.a <= 0.0 and o.delta == 0.0
        assert o.state != "ENGAGED" or o.reason == "engaged, waiting for the first command"


@hsettings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.sampled_from(["frozen", "backwards"]), st.floats(0.001, 5.0))
def test_a_broken_clock_always_stops_an_engaged_gate(n_ok, fault, size):
    s = GateSettings()
    g = engaged_gate(s)
    t = 0.0
    for _ in range(n_ok):
        t = round(t + DT, 9)
        g.update(t, (0.0, 0.5), True, clock=1000.0 + t, stamp=1000.0 + t)
    clock = 1000.0 + t - (size if fault == "backwards" else 0.0)
    outs = []
    for _ in range(int(s.clock_freeze_s / DT) + 2):
        t = round(t + DT, 9)
        outs.append(g.update(t, (0.0, 0.5), True, clock=clock, stamp=clock))
    assert outs[-1].brake_request and "node clock" in outs[-1].reason


# ------------------------------------------------------------------------------------- engage arbiter


def test_car_engage_switch_decides_ros_only_requests():
    from idc_bridge.engage import CarEngageSignal, EngageArbiter

    on, off = CarEngageSignal(True, True, True), CarEngageSignal(True, False, True)
    a = EngageArbiter(hold_s=0.15)
    clock = iter(0.1 * k for k in range(1000))

    def step(signal, n=1):  # n updates, 0.1 s apart
        for _ in range(n):
            st = a.update(signal, next(clock))
        return st

    assert step(on, 5).state == "DISENGAGED"  # a switch already on at start engages nothing
    assert a.request(True) and not step(on, 5).engaged  # nor a request that comes later
    assert step(off).state == "REQUESTED"
    st = step(on, 2)  # the driver's 0 -> 1 edge while requested: engaged once it stayed on for hold_s
    assert not st.engaged and "engaging after" in st.reason
    assert step(on).engaged
    step(off)
    assert not step(on).engaged and not step(off).engaged and not step(on, 2).engaged  # one frame "on": nothing
    assert step(on).engaged
    assert a.request(False) and not a.engaged  # a ROS disengage is obeyed at once
    assert a.request(True) and not step(on, 5).engaged  # ... and a new request needs a new driver edge
    step(off)
    assert step(on, 3).engaged
    # a bad or stale status frame, or the car not ready: disengaged, and a new edge is needed afterwards
    st = step(CarEngageSignal(False, reason="VEHICLE_STATUS: timeout"))
    assert not st.engaged and st.state == "UNAVAILABLE" and "timeout" in st.reason
    assert not step(on, 5).engaged
    step(off)
    assert step(on, 3).engaged
    assert not step(CarEngageSignal(True, True, False)).engaged and not step(on, 5).engaged
    # only bools are requests: the string "false" (or 1) is refused, and disengages
    step(off)
    assert step(on, 3).engaged
    for value in ("false", "true", 1, None):
        assert not a.request(value) and not step(on, 3).engaged
    assert a.refused["request_type"] == 4 and "must be a bool" in a.last_refusal


def test_clock_pair_rereads_when_the_thread_waited_between_the_readings():
    """A 0.6 s wait between the steady and the node clock reading reads to the gate as the node clock jumping
    0.6 s ahead; the pair is read again and the tight reading kept, and the gate goes on."""
    steady = iter([0.64, 1.24, 1.24, 1.241]).__next__  # first pair 0.6 s apart, the second 1 ms
    node = iter([91.24, 91.2405]).__next__
    now, clock = read_clock_pair(steady, node)
    assert now == pytest.approx(1.2405) and clock == pytest.approx(91.2405)
    for (t, c), stops in (((now, clock), False), ((0.64, 91.24), True)):  # the pair; the naive reading
        g = engaged_gate()
        outs = [g.update(DT * k, (0.0, 1.0), True, clock=90.0 + DT * k, stamp=90.0 + DT * k) for k in range(1, 32)]
        assert not outs[-1].brake_request  # last: now 0.62 s, node clock 90.62 s
        out = g.update(t, (0.0, 1.0), True, clock=c, stamp=c)
        assert out.brake_request is stops and ("jumped" in out.reason) is stops, out


def test_clock_pair_keeps_the_tightest_of_its_tries():
    steady = iter([0.0, 1.0, 2.0, 2.2, 3.0, 3.5]).__next__
    node = iter([5.0, 6.0, 7.0]).__next__
    assert read_clock_pair(steady, node, max_spread_s=0.01, tries=3) == (pytest.approx(2.1), 6.0)


def test_numbers_spelled_as_strings_are_malformed_not_numbers():
    """A ``now`` of "12.5" read as 12.5 s was a 16 s jump of the gate's clock; a command ("0.1", "1.0") was
    followed. Neither is a number: the clock is broken (the gate stops, braking at its fault step) and the
    command non-finite (the gate stops)."""
    g = engaged_gate()
    out, t = run(g, DT, 0.5, (0.0, 1.0))
    assert out[-1].state == "ENGAGED"
    o = g.update("12.5", (0.0, 1.0), True)
    assert o.state == "STOPPING" and "non-finite clock" in o.reason and o.a >= out[-1].a - S.max_jerk_mps3 * 0.1
    g2 = engaged_gate()
    out, t = run(g2, DT, 0.5, (0.0, 1.0))
    o = g2.update(t, ("0.1", "1.0"), True)
    assert o.state == "STOPPING" and "non-finite command" in o.reason
    for bad in (True, [1.0], None, "nan"):
        g3 = engaged_gate()
        out, t = run(g3, DT, 0.5, (0.0, 1.0))
        assert g3.update(t, (bad, 1.0), True).state == "STOPPING", bad
