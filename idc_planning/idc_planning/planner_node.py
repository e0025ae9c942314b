"""ROS 2 node ``planner``: publishes the task's candidate paths (latched) and their RViz markers.

Parameters (see ``config/planner.yaml``): ``scenario_file``, ``task``, the :class:`PlannerSettings`
fields (``mode``, ``point_spacing_m``, ``lead_in_m``, ``lead_out_m``, ``speed.*``) and, for the realtime
mode, ``replan_period_s``. Subscribes ``task`` (switches task) and, in realtime mode, ``ego_state``.
"""

from __future__ import annotations

import math
import sys

from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import MarkerArray

from .path_msgs import candidate_markers, encode_candidates, quaternion_to_yaw
from .planner import PlannerSettings, plan
from .resources import DEFAULT_SCENARIO, resolve_config
from .ros_params import declare_settings, read_settings
from .scenario import load_scenario
from .spin_node import run_node

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


class PlannerNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("planner", **kwargs)
        self.declare_parameter("scenario_file", DEFAULT_SCENARIO, ParameterDescriptor(
            description="scenario YAML (path, or name under config/scenarios)"))
        self.declare_parameter("task", "left", ParameterDescriptor(description="initial task name"))
        self.declare_parameter("replan_period_s", 0.5, ParameterDescriptor(
            description="realtime mode: replanning period [s]",
            floating_point_range=[FloatingPointRange(from_value=0.05, to_value=10.0, step=0.0)]))
        declare_settings(self, PlannerSettings)
        self.settings = read_settings(self, PlannerSettings)
        self.scenario = load_scenario(resolve_config(self.get_parameter("scenario_file").value))
        self.task = self.get_parameter("task").value
        self.scenario.task(self.task)  # raises a clear KeyError for an unknown task
        self.ego_pose: tuple[float, float, float] | None = None

        self.pub_paths = self.create_publisher(MultiDOFJointTrajectory, "idc/candidate_paths", LATCHED)
        self.pub_markers = self.create_publisher(MarkerArray, "idc/candidate_paths/markers", LATCHED)
        self.create_subscription(String, "idc/task", self._on_task, LATCHED)
        if self.settings.mode == "realtime":
            self.create_subscription(Odometry, "idc/ego_state", self._on_ego, STATE)
            self.create_timer(self.get_parameter("replan_period_s").value, self._publish)
        else:
            self._publish()
        self.get_logger().info(
            f"planner: scenario {self.scenario.name} ({self.scenario.source}), task {self.task}, "
            f"mode {self.settings.mode}"
        )

    def _on_task(self, msg: String) -> None:
        task = msg.data.strip()
        if task == self.task:
            return
        if task not in self.scenario.task_names:
            self.get_logger().error(
                f"ignoring unknown task {task!r}; expected one of {list(self.scenario.task_names)}"
            )
            return
        self.task = task
        self.get_logger().info(f"task switched to {task}")
        self._publish()

    def _on_ego(self, msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        pose = (p.x, p.y, quaternion_to_yaw(q.x, q.y, q.z, q.w))
        if all(math.isfinite(v) for v in pose):
            self.ego_pose = pose

    def _publish(self) -> None:
        if self.settings.mode == "realtime" and self.ego_pose is None:
            return
        try:
            paths = plan(self.scenario, self.task, self.settings, self.ego_pose)
        except ValueError as exc:
            self.get_logger().warning(f"no candidates this cycle: {exc}")
            return
        stamp = self.get_clock().now().to_msg()
        self.pub_paths.publish(encode_candidates(paths, stamp))
        self.pub_markers.publish(candidate_markers(paths, stamp))


def main(args: list[str] | None = None) -> int:
    return run_node(PlannerNode, "planner", args, refused=())


if __name__ == "__main__":
    sys.exit(main())
