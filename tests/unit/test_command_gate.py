"""Command gate: semantics, and limits that hold for any input sequence (hypothesis)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings as hsettings, strategies as st

from idc_bridge.command_gate import CommandGate, GateSettings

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


def test_time_backwards_and_jumps():
    g = engaged_gate()
    run(g, DT, 0.5, (0.0, 0.0))
    o1 = g.update(0.5, (0.4, 1.5), True)
    o2 = g.update(0.1, (0.4, 1.5), True)  # backwards: no change allowed
    assert (o2.delta, o2.a) == (o1.delta, o1.a) and o2.enable and not o2.brake_request
    o3 = g.update(1000.0, (0.4, 1.5), True)  # a jump allows one max_step_s of change
    assert o3.delta - o2.delta == pytest.approx(S.max_angle_rate_rps * S.max_step_s)
    assert not o3.brake_request  # the command arrived at 1000 s itself


# ------------------------------------------------------------------------------------- properties

weird = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-2, 2), st.just(0.0),
                  st.sampled_from([1e308, -1e308, 5e-324]))
time_step = st.one_of(st.floats(0.0, 0.05), st.floats(-1.0, 1.0), st.sampled_from([math.nan, math.inf, -math.inf,
                                                                                   1e6, -1e6, 0.3, 0.31]))
step = st.tuples(time_step, st.one_of(st.none(), st.tuples(weird, weird)), st.booleans(),
                 st.one_of(st.none(), weird))
gate_settings = st.builds(GateSettings, max_front_wheel_angle_rad=st.floats(0.05, 1.0),
                          max_angle_rate_rps=st.floats(0.01, 5.0), a_min_mps2=st.floats(-10.0, -2.0),
                          a_max_mps2=st.floats(0.1, 10.0), max_jerk_mps3=st.floats(0.1, 100.0),
                          command_timeout_s=st.floats(0.01, 1.0), brake_decel_mps2=st.floats(0.1, 2.0),
                          max_step_s=st.floats(0.01, 1.0), start_disengaged=st.booleans(), latch_stop=st.booleans())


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
        if o.enable:
            assert abs(o.delta - prev_d) <= s.max_angle_rate_rps * dt + 1e-9
            assert abs(o.a - prev_a) <= s.max_jerk_mps3 * dt + 1e-9
        else:
            assert o.a == 0.0 and not o.brake_request
        if o.brake_request:
            assert o.delta == prev_d  # steering held
        prev_d, prev_a = o.delta, o.a
