"""Input QoS per topic as parameters (``qos.<topic>.*``): sensor inputs are best effort by default, so a
best-effort sensor publisher is matched and its data used; a node told ``reliable`` refuses to match it."""

from __future__ import annotations

import time
import uuid

import pytest
import rclpy
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from idc_planning.planner_node import PlannerNode

pytestmark = pytest.mark.ros


def _ego(clock) -> Odometry:
    msg = Odometry()
    t = clock.now().nanoseconds
    msg.header.stamp = Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.orientation.w = 1.875, -45.0, 1.0
    return msg


def _run_planner(extra: list[Parameter]) -> tuple[int, object, dict]:
    """A realtime planner and a best-effort (sensor data) ego publisher: (subscriptions matched, the planner's
    cached pose after 2 s of publishing, the planner's ego subscription QoS as the graph reports it)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/qos{uuid.uuid4().hex[:8]}"
    try:
        planner = PlannerNode(
            context=ctx,
            namespace=ns,
            parameter_overrides=[Parameter("mode", value="realtime"), Parameter("replan_period_s", value=0.1), *extra],
        )
        probe = rclpy.create_node("probe", context=ctx, namespace=ns)
        pub = probe.create_publisher(Odometry, "idc/ego_state", qos_profile_sensor_data)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(planner)
        ex.add_node(probe)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            pub.publish(_ego(probe.get_clock()))
            ex.spin_once(timeout_sec=0.05)
        infos = probe.get_subscriptions_info_by_topic(f"{ns}/idc/ego_state")
        qos = (
            {
                "reliability": infos[0].qos_profile.reliability,
                "durability": infos[0].qos_profile.durability,
                "depth": infos[0].qos_profile.depth,
            }
            if infos
            else {}
        )
        matched, pose = pub.get_subscription_count(), planner.ego_pose
        ex.shutdown()
        planner.destroy_node()
        probe.destroy_node()
        return matched, pose, qos
    finally:
        rclpy.shutdown(context=ctx)


def test_a_best_effort_sensor_publisher_is_matched_by_default_and_refused_when_told_reliable():
    matched, pose, qos = _run_planner([])
    assert matched == 1 and pose is not None and pose[:2] == (1.875, -45.0)
    assert qos["reliability"] == ReliabilityPolicy.BEST_EFFORT and qos["durability"] == DurabilityPolicy.VOLATILE
    matched, pose, qos = _run_planner(
        [Parameter("qos.ego_state.reliability", value="reliable"), Parameter("qos.ego_state.depth", value=3)]
    )
    assert matched == 0 and pose is None  # RELIABLE never matches a BEST_EFFORT publisher
    assert qos["reliability"] == ReliabilityPolicy.RELIABLE


def test_a_bad_qos_value_is_refused_at_start_naming_the_parameter():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(Exception, match="qos.task.reliability"):
            PlannerNode(
                context=ctx,
                namespace=f"/qos{uuid.uuid4().hex[:8]}",
                parameter_overrides=[Parameter("qos.task.reliability", value="sometimes")],
            )
    finally:
        rclpy.shutdown(context=ctx)


def test_latched_inputs_keep_their_latched_defaults():
    from idc_planning import ros_params
    from idc_planning.qos import BridgeInputQos, TrackerInputQos

    leaves = {name: info["default"] for name, _, info in ros_params._leaves(TrackerInputQos)}
    assert (leaves["task.reliability"], leaves["task.durability"], leaves["task.depth"]) == (
        "reliable",
        "transient_local",
        1,
    )
    assert leaves["candidate_paths.durability"] == "transient_local"
    assert (
        leaves["ego_state.reliability"],
        leaves["surrounding_vehicles.reliability"],
        leaves["traffic_lights.reliability"],
    ) == ("best_effort",) * 3
    bridge = {name: info["default"] for name, _, info in ros_params._leaves(BridgeInputQos)}
    assert bridge["control_cmd.reliability"] == "reliable" and bridge["engage.durability"] == "transient_local"
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    from idc_planning.spin_node import qos_profile

    assert qos_profile(TrackerInputQos().task) == latched
