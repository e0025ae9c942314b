"""The bridge in car mode with real rclpy and a wall-clock simulated car on a virtual CAN bus."""

import json
import threading
import time
import uuid

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory

from idc_bridge.can_interface import CanBusSettings, CanMapping
from idc_bridge.vehicle_sim import VehicleSimRunner
from idc_control.msgs import decode_ego_state, encode_command
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

pytestmark = [pytest.mark.ros, pytest.mark.flaky(reruns=2, reruns_delay=2)]
STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _wait_for(condition, timeout_s: float) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` [s] pass (a loaded machine only makes this slower)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


def test_car_mode_engage_drive_and_brake_when_commands_stop(tmp_path, monkeypatch):
    from idc_bridge.bridge_node import BridgeNode

    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    sc = load_scenario(resolve_config("crossroad"))
    channel = f"car_{uuid.uuid4().hex[:8]}"
    lane = sc.lanes["south_in_0"]
    x0 = np.array([*(lane.end - 40 * lane.direction), 0.0, 0.0, lane.heading, 0.0])
    car = VehicleSimRunner(CanBusSettings(interface="virtual", channel=channel), CanMapping(), sc, initial_state=x0)
    car.start()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/b{uuid.uuid4().hex[:8]}"
    bridge = BridgeNode(
        context=ctx,
        namespace=ns,
        parameter_overrides=[
            rclpy.parameter.Parameter("mode", value="car"),
            rclpy.parameter.Parameter("warm_up_s", value=5.0),
            rclpy.parameter.Parameter("can.interface", value="virtual"),
            rclpy.parameter.Parameter("can.channel", value=channel),
            # generous: this test process runs the bridge, the car and the "tracker" under one GIL, and its car
            # thread can miss its frames for half a second (VEHICLE_STATUS would time out and disengage)
            rclpy.parameter.Parameter("gate.command_timeout_s", value=1.0),
            rclpy.parameter.Parameter("mapping.timeout_factor", value=20.0),
        ],
    )
    io = rclpy.create_node("io", context=ctx, namespace=ns)
    ego_msgs, veh_msgs, light_msgs, engage_states = [], [], [], []
    io.create_subscription(Odometry, "idc/ego_state", lambda m: ego_msgs.append((time.monotonic(), m)), STATE)
    io.create_subscription(String, "idc/engage_state", lambda m: engage_states.append(json.loads(m.data)), LATCHED)
    io.create_subscription(PointCloud2, "idc/surrounding_vehicles", lambda m: veh_msgs.append(m), STATE)
    io.create_subscription(JointState, "idc/traffic_lights", lambda m: light_msgs.append(m), STATE)
    cmd_pub = io.create_publisher(JointTrajectory, "idc/control_cmd", STATE)
    engage = io.create_publisher(Bool, "idc/engage", LATCHED)
    ex = MultiThreadedExecutor(context=ctx)
    ex.add_node(bridge)
    ex.add_node(io)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        assert _wait_for(lambda: ego_msgs and veh_msgs and light_msgs, 15.0), (len(ego_msgs), len(veh_msgs))
        np.testing.assert_allclose(decode_ego_state(ego_msgs[-1][1])[:2], x0[:2], atol=0.05)  # RTK -> map frame
        # the tracker publishes at 10 Hz all along, as on the car
        sending = threading.Event()
        sending.set()

        def tracker():
            while sending.is_set():  # stamped with the clock, as the tracker does
                cmd_pub.publish(encode_command(np.array([[0.0, 1.0]]), io.get_clock().now().to_msg()))
                time.sleep(0.1)

        tracker_thread = threading.Thread(target=tracker, daemon=True)
        tracker_thread.start()
        time.sleep(1.0)
        assert car.state()[2] < 0.05  # disengaged: commands do not move the car
        assert engage_states and engage_states[-1]["state"] == "DISENGAGED", engage_states
        engage.publish(Bool(data=True))  # the stack's request: not enough
        assert _wait_for(lambda: engage_states[-1]["state"] == "REQUESTED", 10.0), engage_states[-1]
        time.sleep(0.5)
        assert not bridge.gate.last.enable and car.state()[2] < 0.05
        car.set_driver_engage(True)  # the driver's engage switch on the car
        assert _wait_for(lambda: bridge.gate.last and bridge.gate.last.enable, 10.0), (
            bridge.arbiter.state,
            bridge.gate.last,
        )
        assert _wait_for(lambda: engage_states[-1]["state"] == "ENGAGED", 5.0), engage_states[-1]
        # about 1 m/s^2 after the jerk-limited start: 0.8 m/s within ~1.5 s on an idle machine
        assert _wait_for(lambda: decode_ego_state(ego_msgs[-1][1])[2] > 0.8, 10.0), bridge.gate.last
        sending.clear()
        tracker_thread.join()
        v_peak = car.state()[2]
        # commands stopped: after the timeout the gate requests braking, ramped at the jerk limit to -2 m/s^2
        assert _wait_for(lambda: car.state()[2] <= v_peak - 0.8, 10.0), bridge.gate.last
        assert bridge.gate.last.brake_request
    finally:
        ex.shutdown()
        bridge.destroy_node()
        io.destroy_node()
        rclpy.shutdown(context=ctx)
        car.stop()
