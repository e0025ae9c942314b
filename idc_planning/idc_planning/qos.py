"""Quality of service of the topics each node subscribes, as settings: ROS parameters ``qos.<topic>.*``.

Every input of a node has a :class:`TopicQos` (reliability, durability, history depth) declared as read-only
parameters with the node's other settings (:func:`idc_planning.ros_params.declare_settings`), so a sensor
publisher with another QoS is matched by changing parameters, not code. Defaults:

* sensor inputs (``idc/ego_state``, ``idc/surrounding_vehicles``, ``idc/traffic_lights``): best effort and
  volatile as the sensor-data profile, keep last 1: a best-effort subscription matches reliable and
  best-effort publishers alike, and only the newest message is used (a deeper queue would hand a late node
  older states first); a lost message costs one cycle;
* latched state (``idc/task``, ``idc/candidate_paths``, ``idc/engage``): reliable, transient local, depth 1,
  so that a node started late still gets the last value;
* commands (``idc/control_cmd``): reliable, volatile, depth 1: the one input whose loss acts (the gate brakes
  on a stale command), and the lock-step simulation waits for each one.

The ROS profile is built from these in the nodes' shell (:func:`idc_planning.spin_node.qos_profile`). The topic
table with every default: ``docs/TOPICS.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .settings import setting


@dataclass(frozen=True)
class TopicQos:
    """QoS of one subscription (history is keep-last ``depth``)."""

    reliability: Literal["reliable", "best_effort"] = setting(
        "best_effort", doc="reliable (never matches a best-effort publisher) or best_effort (matches both)"
    )
    durability: Literal["volatile", "transient_local"] = setting(
        "volatile", doc="transient_local (the latched last value of a late-joining publisher) or volatile"
    )
    depth: int = setting(5, ge=1, le=1000, doc="history depth, keep last [messages]")


#: sensor inputs: best effort as rclpy's qos_profile_sensor_data, keep last 1: only the newest is used
SENSOR_DATA = TopicQos("best_effort", "volatile", 1)
#: latched state: the last value reaches a subscriber that starts later
LATCHED = TopicQos("reliable", "transient_local", 1)
#: commands: every one delivered while the publisher is alive
COMMAND = TopicQos("reliable", "volatile", 1)


@dataclass(frozen=True)
class PlannerInputQos:
    """The planner's subscriptions."""

    task: TopicQos = setting(LATCHED, doc="idc/task (std_msgs/String)")
    ego_state: TopicQos = setting(SENSOR_DATA, doc="idc/ego_state (nav_msgs/Odometry), realtime mode only")


@dataclass(frozen=True)
class TrackerInputQos:
    """The tracker's subscriptions."""

    ego_state: TopicQos = setting(SENSOR_DATA, doc="idc/ego_state (nav_msgs/Odometry)")
    surrounding_vehicles: TopicQos = setting(SENSOR_DATA, doc="idc/surrounding_vehicles (sensor_msgs/PointCloud2)")
    traffic_lights: TopicQos = setting(SENSOR_DATA, doc="idc/traffic_lights (sensor_msgs/JointState)")
    candidate_paths: TopicQos = setting(LATCHED, doc="idc/candidate_paths (trajectory_msgs/MultiDOFJointTrajectory)")
    task: TopicQos = setting(LATCHED, doc="idc/task (std_msgs/String)")


@dataclass(frozen=True)
class BridgeInputQos:
    """The bridge's subscriptions."""

    control_cmd: TopicQos = setting(COMMAND, doc="idc/control_cmd (trajectory_msgs/JointTrajectory)")
    engage: TopicQos = setting(LATCHED, doc="idc/engage (std_msgs/Bool)")
