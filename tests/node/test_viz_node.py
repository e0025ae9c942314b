"""The ``viz`` node over real DDS (localhost only): inputs as the bridge publishes them in, markers, a drawable
point cloud and the ego's pose out; the Foxglove WebSocket server on 127.0.0.1 seen by a real client.

Every test runs the node in a namespace of its own, so that other processes on the same ROS domain cannot
answer in its place.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import uuid

import numpy as np
import pytest

from conftest import SCENARIO_DIR

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2, PointField  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402 - the type of what arrives on idc/viz/ego_pose

from idc_bridge import viz  # noqa: E402
from idc_bridge.foxglove_live import FoxgloveUnavailable  # noqa: E402
from idc_bridge.viz_node import VizNode  # noqa: E402
from idc_control.msgs import encode_ego_state, encode_lights, encode_vehicles  # noqa: E402
from idc_control.situation import VehicleArrays  # noqa: E402
from idc_planning.path_msgs import quaternion_to_yaw  # noqa: E402
from idc_planning.scenario import load_scenario  # noqa: E402
from idc_planning.settings import SettingsError  # noqa: E402
from node_fixtures import spin_each, stop_spinning  # noqa: E402

pytestmark = pytest.mark.ros

SCENARIO_FILE = str(SCENARIO_DIR / "crossroad.yaml")
STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
EGO = np.array([1.875, -40.0, 4.0, 0.0, math.pi / 2, 0.0])
VEHICLES = VehicleArrays(
    np.array([-1.875, 30.0]),
    np.array([20.0, -5.625]),
    np.array([-math.pi / 2, math.pi]),
    np.array([6.0, 0.0]),
    np.array([3, 7]),
    np.array([4.8, 10.0]),
    np.array([2.0, 2.5]),
    ["a", "b"],
)
LIGHTS = {"ns": (2, 12.0), "ew": (0, 12.0), "right": (1, 3.0)}


class Inbox:
    """Messages of one topic, with a blocking wait for one that satisfies a condition."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.messages: list = []

    def __call__(self, msg) -> None:
        with self.cond:
            self.messages.append(msg)
            self.cond.notify_all()

    def wait(self, ok=lambda m: True, timeout: float = 15.0, poke=None):
        """The first message with ``ok(message)``; ``poke()`` (publish the inputs again) every 0.2 s meanwhile."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                hit = next((m for m in self.messages if ok(m)), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no matching message within {timeout} s ({len(self.messages)} received)")
                self.cond.release()
                try:
                    if poke is not None:
                        poke()
                finally:
                    self.cond.acquire()
                self.cond.wait(min(left, 0.2))


@pytest.fixture
def ros():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)

    class Env:
        context = ctx
        namespace = f"/idc_test_{os.getpid()}_{uuid.uuid4().hex[:6]}"
        nodes: list = []
        spinning = None

        @classmethod
        def start(cls, *nodes):
            cls.nodes = list(nodes)
            cls.spinning = spin_each(ctx, cls.nodes)

    try:
        yield Env
    finally:
        if Env.spinning is not None:
            stop_spinning(ctx, Env.nodes, *Env.spinning)
        else:
            for n in Env.nodes:
                n.destroy_node()
            rclpy.try_shutdown(context=ctx)


def make_viz(ros, **params) -> VizNode:
    overrides = [Parameter("scenario_file", value=SCENARIO_FILE)]
    overrides += [Parameter(k.replace("__", "."), value=v) for k, v in params.items()]
    return VizNode(context=ros.context, namespace=ros.namespace, parameter_overrides=overrides)


def _stamp(sec: int):
    from builtin_interfaces.msg import Time

    return Time(sec=sec, nanosec=500)


class Inputs:
    """Publishes ego, vehicles and lights as the bridge does (reliable, depth 1), stamped 42.0000005 s."""

    def __init__(self, io, ego_qos=STATE) -> None:
        self.ego = io.create_publisher(Odometry, "idc/ego_state", ego_qos)
        self.veh = io.create_publisher(PointCloud2, "idc/surrounding_vehicles", STATE)
        self.lights = io.create_publisher(JointState, "idc/traffic_lights", STATE)
        self.vehicles_msg = encode_vehicles(VEHICLES, _stamp(42))

    def __call__(self) -> None:
        self.ego.publish(encode_ego_state(EGO, _stamp(42)))
        self.veh.publish(self.vehicles_msg)
        self.lights.publish(encode_lights(LIGHTS, _stamp(42)))


def _yaw(pose) -> float:
    q = pose.orientation
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def _boxes(msg: MarkerArray, ns: str) -> list[Marker]:
    return [m for m in msg.markers if m.ns == ns and m.action == Marker.ADD]


def test_inputs_in_markers_points_and_pose_out(ros):
    node = make_viz(ros)
    io = rclpy.create_node("viz_probe", namespace=ros.namespace, context=ros.context)
    inbox = {t: Inbox() for t in viz.PUBLISHED}
    for topic, kind in viz.PUBLISHED.items():
        io.create_subscription(kind, topic, inbox[topic], STATE)
    poke = Inputs(io)
    ros.start(node, io)
    assert node.pubs[viz.VEHICLE_MARKERS].topic_name == f"{ros.namespace}/idc/viz/vehicles"

    veh = inbox[viz.VEHICLE_MARKERS].wait(lambda m: len(_boxes(m, "vehicles")) == 2, poke=poke)
    assert veh.markers[0].action == Marker.DELETEALL
    b0, b1 = _boxes(veh, "vehicles")
    assert (b0.pose.position.x, b0.pose.position.y, b1.pose.position.x) == (-1.875, 20.0, 30.0)
    assert _yaw(b0.pose) == pytest.approx(-math.pi / 2) and abs(_yaw(b1.pose)) == pytest.approx(math.pi)
    assert (b1.scale.x, b1.scale.y) == (10.0, 2.5)
    assert (b0.header.stamp.sec, b0.header.stamp.nanosec) == (42, 500)  # the input's stamp, not the node's clock
    codes = viz.route_codes(load_scenario(SCENARIO_FILE))
    assert [m.text for m in _boxes(veh, "vehicle_labels")] == [f"{codes[3]} 6.0 m/s", f"{codes[7]} 0.0 m/s"]

    ego = inbox[viz.EGO_MARKERS].wait(lambda m: _boxes(m, "ego"), poke=poke)
    (box,) = _boxes(ego, "ego")
    assert (box.pose.position.x, box.pose.position.y) == (1.875, -40.0)
    assert _yaw(box.pose) == pytest.approx(math.pi / 2)
    assert (box.scale.x, box.scale.y) == (node.settings.ego_length_m, node.settings.ego_width_m)

    lights = inbox[viz.LIGHT_MARKERS].wait(lambda m: _boxes(m, "light_bars"), poke=poke)
    colour = {(round(m.color.r, 2), round(m.color.g, 2), round(m.color.b, 2)) for m in _boxes(lights, "lamps")}
    assert colour == {viz.LIGHT_RGBA[s][:3] for s in ("green", "red", "yellow")}
    south = next(m.text for m in _boxes(lights, "light_labels") if m.text.startswith("south"))
    assert south == "south: ns green 12 s, right yellow 3 s"

    cloud = inbox[viz.VEHICLE_POINTS].wait(lambda m: m.width == 2, poke=poke)
    assert [(f.name, f.datatype) for f in cloud.fields] == [(n, PointField.FLOAT32) for n in viz.POINT_FIELDS]
    pts = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(2, 4)
    np.testing.assert_allclose(pts[:, :2], [[-1.875, 20.0], [30.0, -5.625]])

    pose: PoseStamped = inbox[viz.EGO_POSE].wait(poke=poke)
    assert pose.header.frame_id == "map" and (pose.pose.position.x, pose.pose.position.y) == (1.875, -40.0)
    odom: Odometry = inbox[viz.EGO_ODOM].wait(poke=poke)
    assert (odom.header.frame_id, odom.child_frame_id) == ("map", "base_link")
    assert odom.twist.twist.linear.x == 4.0


def test_a_best_effort_publisher_is_drawn_and_a_broken_input_is_skipped(ros):
    node = make_viz(ros, labels=False)
    io = rclpy.create_node("viz_probe", namespace=ros.namespace, context=ros.context)
    ego_in = Inbox()
    io.create_subscription(MarkerArray, viz.EGO_MARKERS, ego_in, STATE)
    veh_in = Inbox()
    io.create_subscription(MarkerArray, viz.VEHICLE_MARKERS, veh_in, STATE)
    ego_pub = io.create_publisher(Odometry, "idc/ego_state", qos_profile_sensor_data)
    veh_pub = io.create_publisher(PointCloud2, "idc/surrounding_vehicles", STATE)
    broken = encode_vehicles(VEHICLES)
    broken.fields = [f for f in broken.fields if f.name != "route"]
    ros.start(node, io)

    ego_in.wait(lambda m: _boxes(m, "ego"), poke=lambda: ego_pub.publish(encode_ego_state(EGO)))
    deadline = time.monotonic() + 15.0
    while node.refused["vehicles"] == 0 and time.monotonic() < deadline:
        veh_pub.publish(broken)
        time.sleep(0.1)
    assert node.refused["vehicles"] >= 1 and "route" in node.last_refusal
    assert not veh_in.messages  # nothing drawn from it
    got = veh_in.wait(
        lambda m: len(_boxes(m, "vehicles")) == 2, poke=lambda: veh_pub.publish(encode_vehicles(VEHICLES))
    )  # the node goes on
    assert not [m for m in got.markers if m.type == Marker.TEXT_VIEW_FACING]


def test_an_undeclared_parameter_refuses_to_start(ros):
    with pytest.raises(SettingsError, match="foxglove.prot"):
        make_viz(ros, foxglove__prot=1234)


# ------------------------------------------------------------------------------------------------ Foxglove


class FoxgloveClient:
    """A Foxglove WebSocket client (protocol foxglove.sdk.v1) on loopback: channels it was told of, and the
    messages of the channels it subscribed, by topic."""

    def __init__(self, port: int) -> None:
        websocket = pytest.importorskip("websocket")
        self.ws = websocket.create_connection(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], timeout=10)
        self.channels: dict[str, dict] = {}
        self.by_sub: dict[int, str] = {}
        self.messages: dict[str, list[bytes]] = {}

    def pump(self, until, timeout: float = 15.0, poke=None) -> None:
        deadline = time.monotonic() + timeout
        self.ws.settimeout(0.2)
        while not until():
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"timed out; channels {sorted(self.channels)}, "
                    f"messages { ({t: len(m) for t, m in self.messages.items()}) }"
                )
            if poke is not None:
                poke()
            try:
                frame = self.ws.recv()
            except Exception as exc:  # noqa: BLE001 - websocket's timeout type differs by version
                if "timed out" in str(exc).lower() or type(exc).__name__.endswith("Timeout"):
                    continue
                raise
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    for ch in op["channels"]:
                        self.channels[ch["topic"]] = ch
            elif frame[0] == 1:  # message data: opcode, subscription id (u32), log time (u64), payload
                sub, _ = struct.unpack_from("<IQ", frame, 1)
                self.messages.setdefault(self.by_sub[sub], []).append(bytes(frame[13:]))

    def subscribe(self, topics) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self.by_sub[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self.ws.close()


def test_foxglove_client_on_loopback_receives_the_drawn_and_relayed_topics(ros):
    dynamic = pytest.importorskip("mcap_ros2._dynamic")
    from idc_planning.path_msgs import candidate_markers
    from idc_planning.planner import PlannerSettings, pregenerated_paths

    node = make_viz(ros, foxglove__enabled=True, foxglove__port=0, foxglove__latched_repeat_s=0.2)
    assert node.live is not None and node.settings.foxglove.host == "127.0.0.1"
    io = rclpy.create_node("viz_probe", namespace=ros.namespace, context=ros.context)
    poke = Inputs(io)
    paths = pregenerated_paths(load_scenario(SCENARIO_FILE), "left", PlannerSettings())
    latched = io.create_publisher(MarkerArray, "idc/candidate_paths/markers", LATCHED)
    latched.publish(candidate_markers(paths))  # once, before any client: it must still reach a later one
    ros.start(node, io)

    ns = ros.namespace
    want = {
        f"{ns}/{viz.VEHICLE_MARKERS}",
        f"{ns}/{viz.LIGHT_MARKERS}",
        f"{ns}/idc/candidate_paths/markers",
        f"{ns}/idc/ego_state",
        "/tf",
    }
    client = FoxgloveClient(node.live.port)
    try:
        client.pump(lambda: want <= set(client.channels))
        shown = {f"{ns}/{t}" for t in viz.SHOWN}
        assert shown <= set(client.channels)  # every topic the layouts draw is served
        ch = client.channels[f"{ns}/{viz.VEHICLE_MARKERS}"]
        assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
            "cdr",
            "visualization_msgs/msg/MarkerArray",
            "ros2msg",
        )
        client.subscribe(sorted(want))
        client.pump(lambda: want <= set(client.messages), poke=poke)
    finally:
        client.close()

    def decode(topic):
        ch = client.channels[topic]
        return dynamic.generate_dynamic(ch["schemaName"], ch["schema"])[ch["schemaName"]](client.messages[topic][-1])

    veh = decode(f"{ns}/{viz.VEHICLE_MARKERS}")
    boxes = [m for m in veh.markers if m.ns == "vehicles"]
    assert [(b.pose.position.x, b.scale.x) for b in boxes] == [(-1.875, pytest.approx(4.8)), (30.0, 10.0)]
    cand = decode(f"{ns}/idc/candidate_paths/markers")
    assert sorted(m.text for m in cand.markers if m.text) == sorted(p.id for p in paths)
    assert decode(f"{ns}/idc/ego_state").pose.pose.position.y == -40.0
    assert client.channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"


def test_a_taken_foxglove_port_refuses_to_start_with_one_line(ros):
    foxglove = pytest.importorskip("foxglove")
    taken = foxglove.start_server(host="127.0.0.1", port=0, context=foxglove.Context())
    try:
        with pytest.raises(FoxgloveUnavailable, match=f"127.0.0.1:{taken.port}"):
            make_viz(ros, foxglove__enabled=True, foxglove__port=taken.port)
    finally:
        taken.stop()


def test_the_shipped_parameter_file_starts_the_node(ros, repo_root):
    params = repo_root / "config" / "viz.yaml"
    node = VizNode(context=ros.context, namespace=ros.namespace, cli_args=["--ros-args", "--params-file", str(params)])
    ros.nodes.append(node)
    assert node.settings == viz.VizSettings()  # the file spells out the defaults
    assert node.live is None and len(node.layout.bar_group) == 12


def test_each_input_is_drawn_at_most_max_rate_hz(ros):
    node = make_viz(ros, max_rate_hz=0.001)  # once in 1000 s: the first message of each input only
    io = rclpy.create_node("viz_probe", namespace=ros.namespace, context=ros.context)
    got = Inbox()
    io.create_subscription(MarkerArray, viz.EGO_MARKERS, got, STATE)
    pub = io.create_publisher(Odometry, "idc/ego_state", STATE)
    ros.start(node, io)
    deadline = time.monotonic() + 15.0
    while pub.get_subscription_count() < 1 or node.pubs[viz.EGO_MARKERS].get_subscription_count() < 1:
        assert time.monotonic() < deadline, "viz and probe did not match"
        time.sleep(0.05)
    first = got.wait(poke=lambda: pub.publish(encode_ego_state(EGO)))
    for k in range(20):
        pub.publish(encode_ego_state(EGO + [k, 0, 0, 0, 0, 0]))
        time.sleep(0.02)
    time.sleep(0.5)
    assert got.messages == [first]
