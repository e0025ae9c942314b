"""Closed loop over one python-can ``virtual`` channel, all real threads and buses:

command gate -> CanSender (CONTROL_CMD 50 Hz, HEARTBEAT 10 Hz) -> VehicleSimRunner (ego_step at 100 Hz)
-> VEHICLE_STATE / RTK frames -> CanReceiver -> fusion (RTK -> map frame of the scenario).
"""

from __future__ import annotations

import math
import threading
import time
import uuid

import numpy as np
import pytest

from idc_bridge.can_interface import CanBusSettings, CanMapping, CanReceiver, CanSender, PeriodicJob, VehicleCanCodec
from idc_bridge.command_gate import CommandGate, GateSettings
from idc_bridge.fusion import EgoFusion
from idc_bridge.vehicle_sim import VehicleSimRunner


def wait_for(cond, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_accelerate_then_stale_stop_through_can(crossroad):
    bus = CanBusSettings(interface="virtual", channel=f"loop-{uuid.uuid4().hex}", receive_timeout_s=0.01)
    # generous timeouts: this host's CPUs are shared with training runs; the logic is the same
    mapping = CanMapping(timeout_factor=10.0)
    x0 = np.array([1.75, -40.0, 0.0, 0.0, math.pi / 2, 0.0])  # standstill, facing north
    sim = VehicleSimRunner(bus, mapping, crossroad, initial_state=x0)
    codec = VehicleCanCodec(mapping)
    gate = CommandGate(GateSettings(start_disengaged=False))
    lock = threading.Lock()
    t_start: list[float] = []
    outputs = []

    def control(now):
        t_start or t_start.append(now)
        t = now - t_start[0]
        cmd = (0.0, 1.0) if t < 1.0 else (0.0, 0.0) if t < 1.6 else None  # then the commands stop
        with lock:
            out = gate.update(now, cmd, engaged=True)
            outputs.append((t, out))
        return [codec.encode_control(out.delta, out.a, out.enable, out.brake_request)]

    def heartbeat(now):
        with lock:
            state = gate.last.state_code if gate.last else 0
        return [codec.encode_heartbeat(state)]

    fusion = EgoFusion(crossroad.spec.geodetic_origin, mapping.steering_ratio)
    rx = CanReceiver(bus, VehicleCanCodec(mapping))
    sender = CanSender(
        bus,
        [
            PeriodicJob("cmd", codec.cycle_time_s("CONTROL_CMD"), control),
            PeriodicJob("hb", codec.cycle_time_s("HEARTBEAT"), heartbeat),
        ],
    )
    with sim, rx:
        assert wait_for(lambda: fusion.update(rx.snapshot()).valid, 2.0), fusion.latest.reason
        start = fusion.latest.state.copy()
        np.testing.assert_allclose(start, x0, atol=0.02)  # RTK -> map frame of the scenario, through CAN
        with sender:
            assert wait_for(lambda: bool(t_start), 1.0)
            time.sleep(max(0.0, t_start[0] + 1.5 - time.monotonic()))
            est = fusion.update(rx.snapshot())
            truth = sim.state()
            assert est.valid, est.reason
            # 1 m/s^2 for 1 s, jerk-limited up and down by the gate: 1 m/s
            assert est.state[2] == pytest.approx(1.0, abs=0.15)
            assert est.state[2] == pytest.approx(truth[2], abs=0.05)
            assert est.state[1] - start[1] == pytest.approx(truth[1] - x0[1], abs=0.1)
            assert est.state[1] - start[1] > 0.4 and abs(est.state[0] - start[0]) < 0.05  # moved north
            assert est.state[4] == pytest.approx(math.pi / 2, abs=1e-3)
            # commands stop at 1.6 s: the gate times out, requests a brake, and the car stops
            assert wait_for(lambda: fusion.update(rx.snapshot()).state[2] < 0.01, 3.0), fusion.latest.state
        stopped = fusion.latest
        assert stopped.valid, stopped.reason
        assert stopped.state[1] > est.state[1]
    with lock:
        brakes = [(t, o) for t, o in outputs if o.brake_request]
    assert brakes and 1.6 + gate.s.command_timeout_s - 0.05 <= brakes[0][0] <= 1.6 + gate.s.command_timeout_s + 0.2
    assert "command timeout" in brakes[0][1].reason and brakes[-1][1].a == pytest.approx(-2.0)
    assert all(o.delta == 0.0 for _, o in outputs)
    # the car also received the heartbeat and the bridge ignored its own command frames
    snap = rx.snapshot()
    assert snap.stats.get("ignored", 0) > 50 and snap.stats.get("rejected", 0) == 0
    assert sim.car.commands.snapshot(time.monotonic()).stats.get("accepted", 0) > 50
    assert not sim.running and not rx.running and not sender.running
