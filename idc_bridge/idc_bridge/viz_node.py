"""ROS 2 node ``viz``: the stack as RViz and Foxglove draw it (markers, a drawable point cloud, the ego's pose).

Subscribes ``idc/ego_state``, ``idc/surrounding_vehicles`` and ``idc/traffic_lights`` (``qos.<topic>.*``; best
effort by default, so that it matches reliable and best-effort publishers and never holds one back) and
publishes, for each message it
receives, what :mod:`idc_bridge.viz` builds from it, with the input's header stamp (the lights' markers are
rebuilt, and restamped, only when a state or a shown second changes). Each input is drawn at most
``max_rate_hz`` times a second by the wall clock, and nothing is built for a topic that nobody takes (no matched
subscription, no Foxglove client on it):

* ``idc/viz/vehicles``, ``idc/viz/ego``, ``idc/viz/lights``: visualization_msgs/MarkerArray;
* ``idc/viz/vehicle_points``: sensor_msgs/PointCloud2 with float32 x, y, z, intensity (= speed);
* ``idc/viz/ego_pose`` (geometry_msgs/PoseStamped) and ``idc/viz/ego_odom`` (nav_msgs/Odometry), frame ``map``;
* ``/tf``: ``map`` -> ``base_link``, where the ``tf2_msgs`` package is installed (every ROS install with RViz
  has it; the PyPI wheels of this repository's venv do not, and the node says so once at start).

With ``foxglove.enabled`` it also serves all of that, the planner's and tracker's markers, the selected path,
the command, the lights, ``/diagnostics`` and the engage state to the Foxglove app over WebSocket
(:mod:`idc_bridge.foxglove_live`), bound to ``foxglove.host`` (127.0.0.1 by default).

Every parameter is read at start-up only (a later ``set_parameters`` is refused) and an undeclared one makes
the node refuse to start. An input that cannot be decoded is skipped, counted in ``refused`` and logged.
"""

from __future__ import annotations

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from idc_control.msgs import MessageError, decode_ego_state, decode_lights, decode_vehicles
from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.ros_params import declare_settings, freeze_parameters, read_settings, refuse_unknown_parameters
from idc_planning.scenario import load_scenario
from idc_planning.spin_node import qos_profile, run_node

from .foxglove_live import FoxgloveLive, FoxgloveUnavailable
from .ros2msg import MessageDefinitionError, type_name
from . import viz

RELAY = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)  # matches any publisher, holds none back
OUTPUT = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Relayed to Foxglove as they are: topic -> (type, latched). The inputs go too (speed and lights over time).
RELAYED = {
    "idc/candidate_paths/markers": (MarkerArray, True),
    "idc/tracker/markers": (MarkerArray, False),
    "idc/selected_path": (PathMsg, False),
    "idc/control_cmd": (JointTrajectory, False),
    "idc/ego_state": (Odometry, False),
    "idc/surrounding_vehicles": (PointCloud2, False),
    "idc/traffic_lights": (JointState, False),
    "idc/engage_state": (String, True),
    "idc/episode": (String, True),
    "/diagnostics": (DiagnosticArray, False),
}


def _tf_message_type():
    """tf2_msgs/TFMessage where installed, else None."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


class VizNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("viz", **kwargs)
        self.declare_parameter(
            "scenario_file",
            DEFAULT_SCENARIO,
            ParameterDescriptor(
                description="scenario YAML (path, or name under config/scenarios): where the lights stand",
                read_only=True,
            ),
        )
        declare_settings(self, viz.VizSettings)
        declare_settings(self, viz.VizInputQos, "qos.")
        refuse_unknown_parameters(self)  # every parameter is declared above this line
        self.settings = read_settings(self, viz.VizSettings)
        qos = read_settings(self, viz.VizInputQos, "qos.")
        scenario = load_scenario(resolve_config(self.get_parameter("scenario_file").value))
        self.layout = viz.light_layout(scenario, self.settings)
        self.route_codes = viz.route_codes(scenario)
        #: inputs skipped because they could not be decoded, per input; the latest reason
        self.refused = {"ego": 0, "vehicles": 0, "lights": 0, "parameters": 0}
        self.last_refusal = ""
        self._lights_key: tuple[str, ...] | None = None  # the lights' labels the cached markers show
        self._lights_msg: MarkerArray | None = None
        self._drawn_at = {"ego": -math.inf, "vehicles": -math.inf, "lights": -math.inf}  # [s, monotonic]
        self._min_period = 1.0 / self.settings.max_rate_hz if self.settings.max_rate_hz > 0 else 0.0

        self.pubs = {topic: self.create_publisher(kind, topic, OUTPUT) for topic, kind in viz.PUBLISHED.items()}
        self.resolved = {topic: pub.topic_name for topic, pub in self.pubs.items()}
        tf_type = _tf_message_type()
        self.tf_type = tf_type
        self.pub_tf = self.create_publisher(tf_type, viz.TF_TOPIC, 100) if tf_type is not None else None
        self.create_subscription(Odometry, "idc/ego_state", self._on_ego, qos_profile(qos.ego_state))
        self.create_subscription(
            PointCloud2, "idc/surrounding_vehicles", self._on_vehicles, qos_profile(qos.surrounding_vehicles)
        )
        self.create_subscription(JointState, "idc/traffic_lights", self._on_lights, qos_profile(qos.traffic_lights))

        self.live: FoxgloveLive | None = None
        if self.settings.foxglove.enabled:
            self._start_foxglove()
        where = f", Foxglove on ws://{self.settings.foxglove.host}:{self.live.port}" if self.live else ""
        self.get_logger().info(f"viz: scenario {scenario.name}, {len(self.layout.bar_group)} light bars{where}")
        if self.pub_tf is None:
            self.get_logger().info(
                "viz: tf2_msgs is not installed here: no /tf (map -> "
                f"{self.settings.base_frame}); the pose and odometry topics carry the ego"
            )
        freeze_parameters(self, lambda name, reason: self._refuse("parameters", f"set_parameters {name}"))

    # ------------------------------------------------------------------------------------------ foxglove

    def _resolved(self, topic: str) -> str:
        return self.resolve_topic_name(topic)

    def _start_foxglove(self) -> None:
        topics = {self.resolved[t]: type_name(k) for t, k in viz.PUBLISHED.items()}
        topics |= {self._resolved(t): type_name(k) for t, (k, _) in RELAYED.items()}
        latched = tuple(self._resolved(t) for t, (_, is_latched) in RELAYED.items() if is_latched)
        try:
            self.live = FoxgloveLive(self.settings.foxglove, topics, latched, name=self.get_fully_qualified_name())
        except MessageDefinitionError as exc:
            raise FoxgloveUnavailable(f"viz: cannot describe a relayed message type: {exc}") from None
        live = self.live  # the callbacks keep the server they were made for (destroy_node drops self.live)
        for topic, (kind, is_latched) in RELAYED.items():
            resolved = self._resolved(topic)
            self.create_subscription(
                kind, topic, lambda data, t=resolved: live.log(t, data), LATCHED if is_latched else RELAY, raw=True
            )
        self.create_timer(min(self.settings.foxglove.latched_repeat_s, 1.0), live.repeat_latched)

    def destroy_node(self) -> None:
        if self.live is not None:
            self.live.close()
            self.live = None
        super().destroy_node()

    # -------------------------------------------------------------------------------------------- inputs

    def _refuse(self, kind: str, what: str) -> None:
        self.refused[kind] += 1
        self.last_refusal = what
        self.get_logger().warning(f"viz: skipped {what}", throttle_duration_sec=2.0)

    def _listened(self, topic: str) -> bool:
        """Whether anyone takes ``topic``: a matched subscription (RViz, a recorder) or a Foxglove client."""
        if self.pubs[topic].get_subscription_count() > 0:
            return True
        return self.live is not None and self.live.wanted(self.resolved[topic])

    def _publish(self, topic: str, build) -> None:
        """Publish ``build()`` on ``topic`` if anyone takes it (nothing is built for nobody); serialized once
        for DDS and Foxglove alike."""
        if not self._listened(topic):
            return
        msg = build()
        if self.live is None:
            self.pubs[topic].publish(msg)
            return
        data = serialize_message(msg)
        self.pubs[topic].publish(data)
        self.live.log(self.resolved[topic], data)

    def _due(self, kind: str) -> bool:
        """Whether input ``kind`` is to be drawn now (``max_rate_hz``); counts the time from here if so."""
        now = time.monotonic()
        if now - self._drawn_at[kind] < self._min_period:
            return False
        self._drawn_at[kind] = now
        return True

    def _on_ego(self, msg: Odometry) -> None:
        if not self._due("ego"):
            return
        try:
            ego = decode_ego_state(msg)
        except MessageError as exc:
            self._refuse("ego", f"ego state: {exc}")
            return
        stamp = msg.header.stamp
        s = self.settings
        self._publish(viz.EGO_MARKERS, lambda: viz.ego_markers(ego, s, stamp))
        if not viz.ego_is_drawable(ego):
            self._refuse("ego", f"ego state with a non-finite pose {ego[[0, 1, 4]].tolist()}")
            return
        self._publish(viz.EGO_POSE, lambda: viz.ego_pose(ego, stamp))
        self._publish(viz.EGO_ODOM, lambda: viz.ego_odometry(ego, s, stamp))
        tf = viz.ego_transform(ego, s, stamp)
        if self.pub_tf is not None:
            self.pub_tf.publish(self.tf_type(transforms=[tf]))
        if self.live is not None:
            r = tf.transform.rotation
            self.live.log_transform(
                tf.header.frame_id,
                tf.child_frame_id,
                tf.transform.translation.x,
                tf.transform.translation.y,
                r.z,
                r.w,
                stamp.sec * 1_000_000_000 + stamp.nanosec,
            )

    def _on_vehicles(self, msg: PointCloud2) -> None:
        if not self._due("vehicles"):
            return
        try:
            vehicles = decode_vehicles(msg)
        except MessageError as exc:
            self._refuse("vehicles", f"surrounding vehicles: {exc}")
            return
        stamp, s = msg.header.stamp, self.settings
        self._publish(viz.VEHICLE_MARKERS, lambda: viz.vehicle_markers(vehicles, self.route_codes, s, stamp))
        self._publish(viz.VEHICLE_POINTS, lambda: viz.vehicle_points(vehicles, s, stamp))

    def _on_lights(self, msg: JointState) -> None:
        if not self._due("lights"):
            return
        if len(msg.velocity) not in (0, len(msg.name)) or len(msg.position) != len(msg.name):
            self._refuse(
                "lights",
                f"traffic lights with {len(msg.name)} names, {len(msg.position)} states and {len(msg.velocity)} times",
            )
            return
        states = decode_lights(msg)
        seconds = dict(zip(msg.name, msg.velocity))

        def build() -> MarkerArray:
            # the lights change about once a second (their labels count whole seconds): rebuilt only then
            key = tuple(viz.light_text(g, states.get(g), seconds.get(g)) for g in self.layout.groups)
            if key != self._lights_key:
                self._lights_key = key
                self._lights_msg = viz.light_markers(self.layout, states, seconds, self.settings, msg.header.stamp)
            return self._lights_msg

        self._publish(viz.LIGHT_MARKERS, build)


def main(args: list[str] | None = None) -> int:
    return run_node(VizNode, "viz", args, refused=(FoxgloveUnavailable,))


if __name__ == "__main__":
    sys.exit(main())
