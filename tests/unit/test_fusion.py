"""Ego-state fusion and the simulated car's core (deterministic, no threads, no bus)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idc_bridge.can_interface import CanMapping, FrameTracker, VehicleCanCodec
from idc_bridge.fusion import EgoFusion, FusionSettings, ego_from_snapshot, lateral_velocity
from idc_bridge.geodesy import LeverArm
from idc_bridge.vehicle_sim import CarCommand, SimSettings, SimulatedCar
from idc_control.vehicle import VehicleParams, ego_step
from idc_planning.scenario import GeodeticOrigin

ORIGIN = GeodeticOrigin(latitude_deg=31.137, longitude_deg=120.585, altitude_m=0.0)
P = VehicleParams()


@pytest.mark.parametrize("v", [2.0, 8.0, 15.0])
def test_steady_state_lateral_velocity_matches_ego_model(v):
    x = np.array([0.0, 0.0, v, 0.0, 0.0, 0.0])
    for _ in range(3000):
        x = ego_step(x, np.array([0.03, 0.0]), P, dt=0.01)
        x[2] = v  # hold the speed (the model's vy*omega term would change it)
    est = lateral_velocity(v, x[5], 0.03, P, "steady_state")
    assert est == pytest.approx(x[3], rel=1e-6, abs=1e-9)
    if v == 2.0:  # at low speed: close to the kinematic estimate
        assert lateral_velocity(v, x[5], 0.03, P, "kinematic") == pytest.approx(x[3], rel=0.05)
    assert lateral_velocity(v, x[5], 0.03, P, "zero") == 0.0


def _drive(car, tracker, cmd_codec, t0, t1, cmd, dt=0.01):
    t = t0
    while t < t1 - 1e-9:
        car.receive(cmd_codec.encode_control(*cmd), t)
        for f in car.frames(t):  # the state at t
            tracker.handle(f, t)
        car.step(dt, car.command(t))
        t = round(t + dt, 9)
    return t


def test_fused_state_through_codec_and_lever_arm():
    arm = LeverArm(forward_m=1.2, left_m=-0.3)
    codec = VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN, P, SimSettings(lever_arm=arm), state=np.array([5.0, -3.0, 0, 0, 0.7, 0]))
    tr = FrameTracker(VehicleCanCodec(), codec.vehicle_messages)
    t = _drive(car, tr, VehicleCanCodec(), 0.0, 2.0, (0.05, 1.0, True, False))
    fusion = EgoFusion(ORIGIN, codec.mapping.steering_ratio, P, FusionSettings(lever_arm=arm))
    est = fusion.update(tr.snapshot(t))
    assert est.valid, est.reason
    assert est.front_wheel_angle == pytest.approx(0.05, abs=2e-4)
    np.testing.assert_allclose(est.state[[0, 1, 4]], car.state[[0, 1, 4]], atol=0.03)
    np.testing.assert_allclose(est.state[[2, 5]], car.state[[2, 5]], atol=0.03)  # last frame 20 ms old
    # a wrong lever arm in the fusion shows up as a pose error of its size
    wrong = ego_from_snapshot(tr.snapshot(t), ORIGIN, 15.0, P, FusionSettings())
    assert math.hypot(*(wrong.state[:2] - est.state[:2])) == pytest.approx(math.hypot(1.2, 0.3), abs=0.01)


def test_fusion_invalid_reasons():
    codec = VehicleCanCodec()
    tr = FrameTracker(codec, codec.vehicle_messages)
    est = ego_from_snapshot(tr.snapshot(0.0), ORIGIN, 15.0)
    assert not est.valid and "never received" in est.reason and np.isnan(est.state).all()
    car = SimulatedCar(VehicleCanCodec(), ORIGIN, settings=SimSettings(fix_quality=5))
    t = _drive(car, tr, VehicleCanCodec(), 0.0, 0.2, (0.0, 0.0, True, False))
    est = ego_from_snapshot(tr.snapshot(t), ORIGIN, 15.0)
    assert not est.valid and "fix quality 5 not accepted" in est.reason
    assert ego_from_snapshot(tr.snapshot(t), ORIGIN, 15.0, settings=FusionSettings(accepted_fix_quality=(4, 5))).valid
    est = ego_from_snapshot(tr.snapshot(t + 0.2), ORIGIN, 15.0, settings=FusionSettings(accepted_fix_quality=(5,)))
    assert not est.valid and "VEHICLE_STATE: timeout" in est.reason and "RTK_LATITUDE" not in est.reason


def test_extrapolation_to_now():
    codec = VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN, state=np.array([0.0, 0.0, 10.0, 0.0, math.pi / 2, 0.0]))
    tr = FrameTracker(VehicleCanCodec(), codec.vehicle_messages)
    t = _drive(car, tr, VehicleCanCodec(), 0.0, 0.04, (0.0, 0.0, True, False))  # frames at t = 0 only for RTK
    snap = tr.snapshot(0.1)
    on = ego_from_snapshot(snap, ORIGIN, 15.0, settings=FusionSettings(accepted_fix_quality=(4,)))
    off = ego_from_snapshot(snap, ORIGIN, 15.0, settings=FusionSettings(extrapolate=False))
    assert off.stamp == 0.0 and off.state[1] == pytest.approx(0.0, abs=0.02)
    assert on.stamp == pytest.approx(0.1) and on.state[1] == pytest.approx(1.0, abs=0.02)  # 10 m/s north x 0.1 s
    assert t == pytest.approx(0.04)


# ------------------------------------------------------------------------------------- simulated car


def test_sim_frames_at_dbc_rates():
    car = SimulatedCar(VehicleCanCodec(), ORIGIN)
    ids = []
    for k in range(100):
        ids += [f.arbitration_id for f in car.frames(k * 0.01)]
    assert ids.count(0x200) == 50 and ids.count(0x300) == 20 and ids.count(0x301) == 20


def test_sim_disabled_modes_brake_request_and_lag():
    x0 = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    coast = SimulatedCar(VehicleCanCodec(), ORIGIN, state=x0)
    coast.step(1.0, None)
    assert coast.state[2] == pytest.approx(5.0)
    hold = SimulatedCar(VehicleCanCodec(), ORIGIN, settings=SimSettings(disabled_mode="hold"), state=x0)
    hold.step(0.5, CarCommand(0.0, 1.0, enable=False))
    hold.step(0.5, CarCommand(0.0, 1.0, enable=False))
    assert hold.state[2] == pytest.approx(3.0)
    assert hold.step(5.0, None)[2] == pytest.approx(2.0)  # max_step_s caps one call at 0.5 s
    for _ in range(4):
        hold.step(0.5, None)
    assert hold.state[2] == 0.0  # stops and holds, does not reverse
    brake = SimulatedCar(VehicleCanCodec(), ORIGIN, state=x0)
    brake.step(0.5, CarCommand(0.0, 1.0, True, brake_request=True))
    assert brake.state[2] == pytest.approx(5.0)
    lag = SimulatedCar(
        VehicleCanCodec(), ORIGIN, settings=SimSettings(steering_time_constant_s=0.2, accel_time_constant_s=0.5)
    )
    lag.step(0.2, CarCommand(0.2, 1.0))
    assert lag.delta == pytest.approx(0.2 * (1 - math.exp(-1.0)), rel=1e-6)
    assert lag.a == pytest.approx(1.0 * (1 - math.exp(-0.4)), rel=1e-6)


def test_sim_ignores_bad_and_stale_commands():
    codec, ctl = VehicleCanCodec(), VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN)
    car.receive(ctl.encode_control(0.1, 1.0, True), 0.0)
    assert car.command(0.05) == CarCommand(pytest.approx(0.1), pytest.approx(1.0), True, False)
    assert car.command(0.2) is None  # 5 x 20 ms without a frame
    bad = ctl.encode_control(0.1, 1.0, True)
    bad.data[1] ^= 0xFF
    car.receive(bad, 0.21)
    assert car.command(0.21) is None
    mapping = CanMapping(timeout_factor=2.0)
    car2 = SimulatedCar(VehicleCanCodec(mapping), ORIGIN)
    car2.receive(VehicleCanCodec(mapping).encode_control(0.0, 1.0, False), 0.0)
    assert car2.command(0.03) == CarCommand(0.0, pytest.approx(1.0), False, False)
    assert car2.command(0.05) is None


# ------------------------------------------------------------------------------------- plausibility


def _spoof_fix(tracker, codec, t, x, y, phi):
    """An attacker's RTK_LATITUDE + RTK_LONGITUDE pair with the next counters and valid checksums."""
    from idc_bridge.geodesy import cg_pose_to_rtk

    lat, lon, _, _ = cg_pose_to_rtk(x, y, phi, ORIGIN, LeverArm())
    counters = tracker.snapshot(t).counters
    for msg, q, v in (("RTK_LATITUDE", "latitude", lat), ("RTK_LONGITUDE", "longitude", lon)):
        assert tracker.handle(codec.encode(msg, {q: v}, counter=(counters[msg] + 1) % 256), t).ok


def test_spoofed_rtk_jump_is_rejected_reported_and_not_fused():
    codec = VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN, state=np.array([0.0, 0.0, 8.0, 0.0, math.pi / 2, 0.0]))
    tr = FrameTracker(VehicleCanCodec(), codec.vehicle_messages)
    fusion = EgoFusion(ORIGIN, 15.0)
    cmd, atk = VehicleCanCodec(), VehicleCanCodec()
    t, poses, spoofed_at = 0.0, [], None
    for k in range(100):  # 1 s at 100 Hz, fused at 20 Hz
        car.receive(cmd.encode_control(0.0, 0.0, True), t)
        for f in car.frames(t):
            tr.handle(f, t)
        if k == 42:  # right after a genuine fix at 0.40 s: a spoofed fix 100 m further north
            spoofed_at = t
            _spoof_fix(tr, atk, t, car.state[0], car.state[1] + 100.0, car.state[4])
        if k % 5 == 3:
            est = fusion.update(tr.snapshot(t))
            if est.valid:
                poses.append((t, est.state.copy(), car.state.copy(), est.note))
            else:  # the genuine fix after the spoofed one repeats its counter: refused, that message invalid
                assert "counter repeated" in est.reason and 0.45 < t < 0.5, (t, est.reason)
        car.step(0.01, car.command(t))
        t = round(t + 0.01, 9)
    assert fusion.rejected["rtk_jump"] == 1 and "rejected: 100.1" in fusion.last_rejection
    assert any("RTK fix rejected" in note for *_, note in poses)
    for _, est, truth, _ in poses:  # never more than dead reckoning's error from the truth
        assert math.hypot(*(est[:2] - truth[:2])) < 0.1
    speeds = [math.hypot(*(b[1][:2] - a[1][:2])) / (b[0] - a[0]) for a, b in zip(poses, poses[1:])]
    assert max(speeds) < 8.0 + 0.5  # no jump: the fused pose moves at the car's speed
    assert poses[-1][3] == "" and len(poses) == 19  # the genuine fixes were accepted again after the spoofed one
    assert spoofed_at == pytest.approx(0.42)


def test_mixed_fixes_invalid_and_a_receiver_that_stays_off_keeps_the_pose_lost():
    codec = VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN, state=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    tr = FrameTracker(VehicleCanCodec(), codec.vehicle_messages)
    fusion = EgoFusion(ORIGIN, 15.0)
    for f in car.frames(0.0):
        tr.handle(f, 0.0)
    assert fusion.update(tr.snapshot(0.0)).valid
    # only the latitude of the next fix arrives: latitude and longitude would be from different fixes
    nxt = (tr.snapshot(0.0).counters["RTK_LATITUDE"] + 1) % 256
    tr.handle(VehicleCanCodec().encode("RTK_LATITUDE", {"latitude": ORIGIN.latitude_deg}, counter=nxt), 0.05)
    est = fusion.update(tr.snapshot(0.05))
    assert not est.valid and "different fixes" in est.reason
    # the receiver jumps 5 m (a wrong fix, or a spoofer that took over the RTK messages): rejected, the pose
    # dead-reckoned for max_extrapolation_s, then lost, and it stays lost while the receiver stays off
    car.state[1] += 5.0
    t, results = 0.05, []

    def run_until(t_end, t):
        while t < t_end:
            t = round(t + 0.01, 9)
            for f in car.frames(t):
                tr.handle(f, t)
            results.append((t, fusion.update(tr.snapshot(t))))
        return t

    t = run_until(2.0, t)
    valid = [(t, r) for t, r in results if r.valid]
    assert valid and max(t for t, _ in valid) <= 0.05 + fusion.settings.max_extrapolation_s + 0.06
    assert all(abs(r.state[1]) < 0.01 for _, r in valid)  # the 5 m were never fused
    assert "no plausible RTK fix" in results[-1][1].reason and "RTK fix rejected: 5.00 m" in results[-1][1].reason
    assert fusion.rejected["rtk_jump"] >= 30
    # the true position is back: plausible again, valid again
    car.state[1] -= 5.0
    run_until(2.2, t)
    assert results[-1][1].valid and abs(results[-1][1].state[1]) < 0.01


def test_a_gap_is_no_fresh_start_a_spoofed_fix_after_it_is_rejected_the_true_one_accepted():
    """The fusion is not asked for 1 s (a loaded bridge, a silent receiver): the next fix is still checked
    against the pose dead-reckoned over the gap. A spoofer that waited for the gap is refused; the car's own fix,
    8 m further on at 8 m/s, is plausible."""
    codec = VehicleCanCodec()
    car = SimulatedCar(codec, ORIGIN, state=np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0]))
    tr = FrameTracker(VehicleCanCodec(), codec.vehicle_messages)
    fusion, atk = EgoFusion(ORIGIN, 15.0), VehicleCanCodec()
    t = 0.0
    for k in range(30):  # 0.3 s, fused every 50 ms
        car.receive(codec.encode_control(0.0, 0.0, True), t)
        for f in car.frames(t):
            tr.handle(f, t)
        if k % 5 == 3:
            assert fusion.update(tr.snapshot(t)).valid
        car.step(0.01, car.command(t))
        t = round(t + 0.01, 9)
    for _ in range(100):  # 1 s that the fusion is not asked
        for f in car.frames(t):
            tr.handle(f, t)
        car.step(0.01, car.command(t))
        t = round(t + 0.01, 9)
    _spoof_fix(tr, atk, t, car.state[0] + 30.0, car.state[1], car.state[4])  # 30 m ahead, right heading
    est = fusion.update(tr.snapshot(t))
    assert not est.valid and fusion.rejected["rtk_jump"] == 1 and "rejected: 30." in fusion.last_rejection
    for _ in range(10):  # the car's own fixes take the RTK messages back
        for f in car.frames(t):
            tr.handle(f, t)
        car.step(0.01, car.command(t))
        t = round(t + 0.01, 9)
        est = fusion.update(tr.snapshot(t))
    assert est.valid and est.note == "" and math.hypot(*(est.state[:2] - car.state[:2])) < 0.5
