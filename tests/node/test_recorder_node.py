"""The recorder node over DDS: latched topics published before it started, a best-effort publisher it must
re-subscribe to, topics of other namespaces left out; the files closed on shutdown."""

import time
import uuid

import pytest

pytestmark = pytest.mark.ros


def test_recorder_takes_every_idc_topic_whatever_its_publishers_qos(tmp_path):
    import numpy as np
    import rclpy
    from mcap_ros2.reader import read_ros2_messages
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import String

    from idc_bridge.recorder_node import RecorderNode
    from idc_control.msgs import decode_ego_state, encode_ego_state

    ns = f"/rec{uuid.uuid4().hex[:6]}"
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    try:
        io = rclpy.create_node("io", context=ctx, namespace=ns)
        other = rclpy.create_node("io", context=ctx, namespace=ns + "x")
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        io.create_publisher(String, "idc/task", latched).publish(String(data="left"))  # before the recorder
        ego_pub = io.create_publisher(Odometry, "idc/ego_state", qos_profile_sensor_data)  # best effort
        odd_pub = io.create_publisher(String, "idc/something_new", 10)  # not one of the stack's topics
        other_pub = other.create_publisher(String, "idc/task", 10)
        rec = RecorderNode(
            context=ctx,
            namespace=ns,
            parameter_overrides=[
                Parameter("output_dir", value=str(tmp_path)),
                Parameter("name", value="r"),
                Parameter("discovery_period_s", value=0.1),
            ],
        )
        for n in (io, other, rec):
            ex.add_node(n)
        deadline = time.monotonic() + 20.0
        sent = 0
        while time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.02)
            ego_pub.publish(encode_ego_state(np.array([sent, 0.0, 1.0, 0.0, 0.0, 0.0])))
            odd_pub.publish(String(data="x"))
            other_pub.publish(String(data="right"))
            sent += 1
            c = rec.recording.counts
            if c.get(f"{ns}/idc/ego_state", 0) >= 20 and c.get(f"{ns}/idc/something_new", 0) >= 5:
                break
        summary = rec.summary()
        rec.destroy_node()  # closes the MCAP file
    finally:
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
    msgs = list(read_ros2_messages(str(tmp_path / "r" / "drive.mcap")))
    topics = {m.channel.topic for m in msgs}
    assert f"{ns}/idc/task" in topics and f"{ns}/idc/something_new" in topics
    assert f"{ns}x/idc/task" not in topics  # another namespace's stack
    ego = [decode_ego_state(m.ros_msg)[0] for m in msgs if m.channel.topic == f"{ns}/idc/ego_state"]
    assert len(ego) >= 20 and ego == sorted(ego)  # in the order sent
    assert [m.ros_msg.data for m in msgs if m.channel.topic == f"{ns}/idc/task"] == ["left"]
    assert summary["messages"][f"{ns}/idc/ego_state"] == len(ego) and summary["can_log"] is None
