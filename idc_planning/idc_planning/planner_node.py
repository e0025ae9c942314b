"""ROS 2 node ``planner``: publishes the task's candidate paths (latched) and their RViz markers.

Parameters (see ``config/planner.yaml``): ``scenario_file``, ``task``, the :class:`PlannerSettings`
fields (``mode``, ``point_spacing_m``, ``lead_in_m``, ``lead_out_m``, ``speed.*``) and, for the realtime
mode, ``replan_period_s``, ``ego_timeout_s`` and ``future_stamp_tolerance_s``. Subscribes ``task``
(switches task) and, in realtime mode, ``ego_state``; publishes its state and refusal counts on
``/diagnostics``.

Every parameter is read at start-up only: a later ``set_parameters`` is refused (and counted), and a
parameter the node does not declare (a misspelt key in the parameter file) makes it refuse to start. In
realtime mode an ego state stamped longer ago than ``ego_timeout_s``, or ahead of the node's clock by more
than ``future_stamp_tolerance_s``, is not planned from (counted once per message, with an ERROR diagnostic
naming the stamp).
"""

from __future__ import annotations

import math
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header, String
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import MarkerArray

from .path_msgs import candidate_markers, encode_candidates, quaternion_to_yaw
from .planner import PlannerSettings, plan
from .qos import PlannerInputQos
from .resources import DEFAULT_SCENARIO, resolve_config
from .ros_params import declare_settings, freeze_parameters, read_settings, refuse_unknown_parameters
from .scenario import load_scenario
from .spin_node import qos_profile, run_node
from .stamps import stamp_ns, stamp_problem

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
MAX_TASK_NAME = 64  # longer task names on idc/task are refused unread [characters]


def _param(doc: str, lo: float | None = None, hi: float | None = None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=doc, read_only=True)
    if lo is not None and hi is not None:
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return d


class PlannerNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("planner", **kwargs)
        d = self.declare_parameter
        d("scenario_file", DEFAULT_SCENARIO, _param("scenario YAML (path, or name under config/scenarios)"))
        d("task", "left", _param("initial task name; switched on idc/task"))
        d("replan_period_s", 0.5, _param("realtime mode: replanning period [s]", 0.05, 10.0))
        d(
            "ego_timeout_s",
            1.0,
            _param("realtime mode: no replanning from an ego state stamped longer ago [s]", 0.01, 10.0),
        )
        d(
            "future_stamp_tolerance_s",
            0.1,
            _param(
                "realtime mode: no replanning from an ego state stamped further ahead of the node's clock [s]", 0.0, 1.0
            ),
        )
        declare_settings(self, PlannerSettings)
        declare_settings(self, PlannerInputQos, "qos.")
        refuse_unknown_parameters(self)  # every parameter is declared above this line
        self.settings = read_settings(self, PlannerSettings)
        qos = read_settings(self, PlannerInputQos, "qos.")
        self.scenario = load_scenario(resolve_config(self.get_parameter("scenario_file").value))
        self.task = self.get_parameter("task").value
        self.scenario.task(self.task)  # raises a clear KeyError for an unknown task
        self.ego_timeout = self.get_parameter("ego_timeout_s").value
        self.future_tolerance = self.get_parameter("future_stamp_tolerance_s").value
        self.ego_pose: tuple[float, float, float] | None = None
        self._ego_stamp_ns = 0
        self._ego_refused = False  # the cached ego state's stamp was refused (counted) already
        #: inputs refused: ego states by stamp, non-finite poses, task names, parameter sets
        self.refused = {"stamp_ego": 0, "ego": 0, "task": 0, "parameters": 0}
        self.last_refusal = ""

        self.pub_paths = self.create_publisher(MultiDOFJointTrajectory, "idc/candidate_paths", LATCHED)
        self.pub_markers = self.create_publisher(MarkerArray, "idc/candidate_paths/markers", LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(String, "idc/task", self._on_task, qos_profile(qos.task))
        if self.settings.mode == "realtime":
            self.create_subscription(Odometry, "idc/ego_state", self._on_ego, qos_profile(qos.ego_state))
            self.create_timer(self.get_parameter("replan_period_s").value, self._publish)
        else:
            self._publish()
        self.get_logger().info(
            f"planner: scenario {self.scenario.name} ({self.scenario.source}), task {self.task}, "
            f"mode {self.settings.mode}"
        )
        freeze_parameters(self, lambda name, reason: self._refuse("parameters", f"set_parameters {name}: refused"))

    def _refuse(self, kind: str, what: str) -> None:
        self.refused[kind] += 1
        self.last_refusal = what
        self._diagnostics(DiagnosticStatus.ERROR, f"refused: {what}")

    def _on_task(self, msg: String) -> None:
        if len(msg.data) > MAX_TASK_NAME:
            self.get_logger().error(
                f"ignoring a task name of {len(msg.data)} characters (at most {MAX_TASK_NAME})",
                throttle_duration_sec=1.0,
            )
            self._refuse("task", f"task name of {len(msg.data)} characters")
            return
        task = msg.data.strip()
        if task == self.task:
            return
        if task not in self.scenario.task_names:
            self.get_logger().error(
                f"ignoring unknown task {task!r}; expected one of {list(self.scenario.task_names)}",
                throttle_duration_sec=1.0,
            )
            self._refuse("task", f"unknown task {task!r}")
            return
        self.task = task
        self.get_logger().info(f"task switched to {task}")
        self._publish()

    def _on_ego(self, msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        pose = (p.x, p.y, quaternion_to_yaw(q.x, q.y, q.z, q.w))
        if all(math.isfinite(v) for v in pose):
            self.ego_pose = pose
            self._ego_stamp_ns = stamp_ns(msg.header.stamp)
            self._ego_refused = False
        else:
            self._refuse("ego", f"non-finite ego pose {pose}")

    def _ego_problem(self) -> str | None:
        """Why the cached ego pose must not be planned from now (its stamp), or ``None``."""
        problem = stamp_problem(
            "ego", self._ego_stamp_ns, self.get_clock().now().nanoseconds, self.ego_timeout, self.future_tolerance
        )
        if problem is not None and not self._ego_refused:
            self._ego_refused = True
            self.get_logger().error(f"not replanning: {problem}", throttle_duration_sec=1.0)
            self._refuse("stamp_ego", problem)
        return problem

    def _publish(self) -> None:
        if self.settings.mode == "realtime" and (self.ego_pose is None or self._ego_problem() is not None):
            return
        try:
            paths = plan(self.scenario, self.task, self.settings, self.ego_pose)
        except ValueError as exc:
            self.get_logger().warning(f"no candidates this cycle: {exc}")
            self._diagnostics(DiagnosticStatus.WARN, f"no candidates: {exc}")
            return
        stamp = self.get_clock().now().to_msg()
        self.pub_paths.publish(encode_candidates(paths, stamp))
        self.pub_markers.publish(candidate_markers(paths, stamp))
        self._diagnostics(DiagnosticStatus.OK, f"{len(paths)} candidates for {self.task}")

    def _diagnostics(self, level: bytes, message: str) -> None:
        st = DiagnosticStatus(level=level, name=f"{self.get_name()}: planner", hardware_id="idc", message=message)
        kv = {
            "task": self.task,
            "mode": self.settings.mode,
            "last_refusal": self.last_refusal,
            **{f"refused_{k}": str(v) for k, v in self.refused.items()},
        }
        st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        self.pub_diag.publish(DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[st]))


def main(args: list[str] | None = None) -> int:
    return run_node(PlannerNode, "planner", args, refused=())


if __name__ == "__main__":
    sys.exit(main())
