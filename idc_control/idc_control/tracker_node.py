"""ROS 2 node ``tracker``: the 10 Hz IDC lower layer (critic selection, actor, QP shield).

Subscribes ``idc/ego_state``, ``idc/surrounding_vehicles``, ``idc/traffic_lights``, ``idc/candidate_paths``
and ``idc/task``; message handlers only cache. A timer at ``rate_hz`` takes the latest inputs and runs
:meth:`Tracker.step`; stale, missing or invalid input gives the controlled stop and an ERROR diagnostic.
Publishes ``idc/control_cmd``, ``idc/selected_path``, ``idc/tracker/markers`` and ``/diagnostics``.

An input is stale when its header stamp is older than its timeout or ahead of the node's clock by more than
``future_stamp_tolerance_s`` (judged when the cycle uses it, each message counted once), or when it arrived
longer ago than its timeout. Candidate paths stamped ahead of the clock are refused. Every parameter is read
at start-up only: a later ``set_parameters`` is refused (and counted), and a parameter the node does not
declare (a misspelt key in the parameter file) makes it refuse to start.
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path as FsPath

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import ColorRGBA, String
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from idc_planning.path_msgs import decode_candidates
from idc_planning.resources import DEFAULT_SCENARIO, config_dir, resolve_config
from idc_planning.ros_params import declare_settings, freeze_parameters, read_settings, refuse_unknown_parameters
from idc_planning.scenario import load_scenario
from idc_planning.settings import SettingsError
from idc_planning.qos import TrackerInputQos
from idc_planning.spin_node import qos_profile, run_node
from idc_planning.stamps import stamp_ns, stamp_problem

from .checkpoint import CheckpointError
from .msgs import decode_ego_state, decode_lights, decode_vehicles, encode_command, encode_path
from .realtime import GcPolicy, GcSettings
from .situation import VehicleArrays
from .tracker import Decision, TrackerSettings, load_tracker
from .tracker import safe_sequence as _safe_sequence

STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
TIMED_INPUTS = ("ego", "vehicles", "lights")
MAX_TASK_NAME = 64  # longer task names on idc/task are refused unread [characters]


def _range(lo: float, hi: float, doc: str) -> ParameterDescriptor:
    return ParameterDescriptor(
        description=doc, read_only=True, floating_point_range=[FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    )


def _fixed(doc: str) -> ParameterDescriptor:
    return ParameterDescriptor(description=doc, read_only=True)


@dataclass
class _Input:
    """One cached input message: when it arrived [s, node clock], its header stamp [ns], and whether its
    stamp was found bad already (so that a refused message is counted once, however many cycles see it)."""

    arrival_s: float
    stamp_ns: int
    msg: object
    refused: bool = False


class TrackerNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("tracker", **kwargs)
        d = self.declare_parameter
        d("scenario_file", DEFAULT_SCENARIO, _fixed("scenario YAML (path or name)"))
        d("task", "left", _fixed("initial task; switched on idc/task"))
        d("models_dir", "models", _fixed("folder of checkpoints (relative: to config/)"))
        d("checkpoint_pattern", "{task}.pt", _fixed("checkpoint file name per task"))
        d(
            "manifest_file",
            "",
            ParameterDescriptor(
                description="SHA-256 manifest (relative: to config/) a checkpoint must be listed in; empty: none",
                read_only=True,
            ),
        )
        d("rate_hz", 10.0, _range(1.0, 50.0, "control rate [Hz]"))
        d("ego_timeout_s", 0.3, _range(0.01, 5.0, "ego state stamped or received longer ago is stale [s]"))
        d(
            "vehicles_timeout_s",
            0.5,
            _range(0.01, 5.0, "surrounding vehicles stamped or received longer ago are stale [s]"),
        )
        d("lights_timeout_s", 1.0, _range(0.01, 10.0, "traffic lights stamped or received longer ago are stale [s]"))
        d(
            "future_stamp_tolerance_s",
            0.1,
            _range(
                0.0, 1.0, "inputs stamped further ahead of the node's clock are stale; candidate paths are refused [s]"
            ),
        )
        declare_settings(self, TrackerSettings)
        declare_settings(self, GcSettings, "gc.")
        declare_settings(self, TrackerInputQos, "qos.")
        refuse_unknown_parameters(self)  # every parameter is declared above this line
        self.settings = read_settings(self, TrackerSettings)
        qos = read_settings(self, TrackerInputQos, "qos.")
        self.scenario = load_scenario(resolve_config(self.get_parameter("scenario_file").value))
        self.rate = self.get_parameter("rate_hz").value
        self.timeouts = {k: self.get_parameter(f"{k}_timeout_s").value for k in TIMED_INPUTS}
        self.future_tolerance = self.get_parameter("future_stamp_tolerance_s").value
        self.tracker = self._load(self.get_parameter("task").value)  # raises: the node refuses to start
        self.task = self.tracker.ctx.task
        self.inputs: dict[str, _Input] = {}
        self.stats = {
            "cycles": 0,
            "missed_deadlines": 0,
            "stops": 0,
            "shield_corrected": 0,
            "shield_fallback": 0,
            "governed": 0,
        }
        #: inputs refused before the core saw them: bad stamps per input, tasks, candidate paths, parameter sets
        self.refused = {**{f"stamp_{k}": 0 for k in (*TIMED_INPUTS, "paths")}, "task": 0, "paths": 0, "parameters": 0}
        self.last_refused: dict[str, str] = {}  # kind -> what its latest refusal was
        self.last_refusal = ""  # the latest of any kind
        self.last_decision: Decision | None = None
        self._last_selected = None

        self.pub_cmd = self.create_publisher(JointTrajectory, "idc/control_cmd", STATE)
        self.pub_sel = self.create_publisher(PathMsg, "idc/selected_path", STATE)
        self.pub_markers = self.create_publisher(MarkerArray, "idc/tracker/markers", 1)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Odometry, "idc/ego_state", lambda m: self._cache("ego", m), qos_profile(qos.ego_state))
        self.create_subscription(
            PointCloud2,
            "idc/surrounding_vehicles",
            lambda m: self._cache("vehicles", m),
            qos_profile(qos.surrounding_vehicles),
        )
        self.create_subscription(
            JointState, "idc/traffic_lights", lambda m: self._cache("lights", m), qos_profile(qos.traffic_lights)
        )
        self.create_subscription(
            MultiDOFJointTrajectory, "idc/candidate_paths", self._on_paths, qos_profile(qos.candidate_paths)
        )
        self.create_subscription(String, "idc/task", self._on_task, qos_profile(qos.task))
        self.period = 1.0 / self.rate
        self._last_tick: float | None = None
        self.create_timer(self.period, self._tick)
        self.get_logger().info(f"tracker: scenario {self.scenario.name}, task {self.task}, {self.rate:g} Hz")
        freeze_parameters(self, self._parameter_refused)
        self.gc_policy = GcPolicy(read_settings(self, GcSettings, "gc."))
        self.gc_policy.after_startup()  # models, scenario and kernels loaded: no collection inside a cycle from here

    def destroy_node(self) -> None:
        self.gc_policy.close()  # the collector is process-wide: give it back to whoever runs next in this process
        super().destroy_node()

    def _refuse(self, kind: str, what: str) -> None:
        self.refused[kind] += 1
        self.last_refused[kind] = self.last_refusal = what

    def _parameter_refused(self, name: str, reason: str) -> None:
        self._refuse("parameters", f"set_parameters {name}: refused")

    # ------------------------------------------------------------------ inputs (handlers only cache)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _cache(self, key: str, msg) -> None:
        self.inputs[key] = _Input(self._now(), stamp_ns(msg.header.stamp), msg)

    def _load(self, task: str):
        self.scenario.task(task)  # an unknown task (KeyError) never becomes part of a file name
        folder = FsPath(self.get_parameter("models_dir").value)
        if not folder.is_absolute():
            folder = config_dir("idc_control") / folder
        ckpt = folder / self.get_parameter("checkpoint_pattern").value.format(task=task)
        manifest = self.get_parameter("manifest_file").value
        if manifest and not FsPath(manifest).is_absolute():
            manifest = config_dir("idc_control") / manifest
        return load_tracker(ckpt, self.scenario, task, self.settings, manifest or None)

    def _on_task(self, msg: String) -> None:
        if len(msg.data) > MAX_TASK_NAME:
            self._refuse("task", f"task name of {len(msg.data)} characters")
            self.get_logger().error(
                f"task refused ({len(msg.data)} characters, at most {MAX_TASK_NAME}), keeping {self.task!r}",
                throttle_duration_sec=1.0,
            )
            return
        task = msg.data.strip()
        if task == self.task:
            return
        try:
            tracker = self._load(task)
        except (CheckpointError, KeyError, SettingsError) as exc:
            self._refuse("task", f"task {task!r}")
            self.get_logger().error(f"task {task!r} refused, keeping {self.task!r}: {exc}", throttle_duration_sec=1.0)
            return
        tracker.last_command = self.tracker.last_command
        self.tracker, self.task = tracker, task
        self.inputs.pop("paths", None)  # wait for this task's candidates
        # the old task's tracker sits in the frozen generation, which no collection walks: unfreeze, and let
        # one full collection (here, once per switch, not inside a cycle) free it and freeze the new one
        self.gc_policy.close()
        self.gc_policy.after_startup()
        self.get_logger().info(f"task switched to {task}")

    def _on_paths(self, msg: MultiDOFJointTrajectory) -> None:
        t_ns = stamp_ns(msg.header.stamp)
        problem = stamp_problem(
            "candidate paths", t_ns, self.get_clock().now().nanoseconds, None, self.future_tolerance
        )  # latched: any age, but not from the future
        if problem is not None:
            self._refuse("stamp_paths", problem)
            self.get_logger().error(f"candidate paths refused: {problem}", throttle_duration_sec=1.0)
            return
        try:
            paths = decode_candidates(msg)
        except ValueError as exc:
            self._refuse("paths", f"candidate paths: {exc}")
            self.get_logger().error(f"candidate paths rejected: {exc}", throttle_duration_sec=1.0)
            return
        if not all(p.id.startswith(f"{self.task}:") for p in paths):
            return  # candidates of another task (the planner has not switched yet)
        self.tracker.set_candidates(paths)
        self.inputs["paths"] = _Input(self._now(), t_ns, paths)

    # ------------------------------------------------------------------ the 10 Hz cycle

    def _inputs(self, now: float, now_ns: int):
        """(ego, vehicles, lights, ages, problem) from the cache; ``ages`` by header stamp [s]."""
        ages = {k: (now_ns - self.inputs[k].stamp_ns) * 1e-9 for k in TIMED_INPUTS if k in self.inputs}
        for k in TIMED_INPUTS:
            if k not in self.inputs:
                return None, None, None, ages, f"no {k} received yet"
            cached = self.inputs[k]
            problem = stamp_problem(k, cached.stamp_ns, now_ns, self.timeouts[k], self.future_tolerance)
            if problem is not None:
                if not cached.refused:
                    cached.refused = True
                    self._refuse(f"stamp_{k}", problem)
                return None, None, None, ages, f"{k} stale: {problem}"
            received = now - cached.arrival_s
            if received > self.timeouts[k]:
                return None, None, None, ages, f"{k} stale (received {received:.3f} s ago > {self.timeouts[k]:.3f} s)"
        if "paths" not in self.inputs:
            return None, None, None, ages, f"no candidate paths for task {self.task}"
        ego = decode_ego_state(self.inputs["ego"].msg)
        problem = self.tracker.envelope_problem(ego)
        if problem is not None:
            return None, None, None, ages, problem
        vehicles = decode_vehicles(self.inputs["vehicles"].msg)
        lights = decode_lights(self.inputs["lights"].msg)
        return ego, vehicles, lights, ages, None

    def _tick(self) -> None:
        t0, cpu0 = time.perf_counter(), time.thread_time()
        clock_now = self.get_clock().now()
        stamp = clock_now.to_msg()  # the command's stamp: when this cycle started, by this node's clock
        now_ns = clock_now.nanoseconds
        now = now_ns * 1e-9
        jitter = None if self._last_tick is None else (now - self._last_tick) - self.period
        self._last_tick = now
        with self.gc_policy.cycle():
            try:
                ego, vehicles, lights, ages, problem = self._inputs(now, now_ns)
                if problem is not None:
                    decision = self.tracker.stop(ego, problem)
                else:
                    decision = self.tracker.step(
                        ego, vehicles if vehicles is not None else VehicleArrays.empty(), lights
                    )
            except Exception as exc:  # noqa: BLE001 - the timer must never die; the car gets the stop
                self.get_logger().error(f"tracker cycle failed: {exc}\n{traceback.format_exc()}")
                ages = {}
                decision = self.tracker.stop(None, f"internal error: {exc}")
            self.pub_cmd.publish(encode_command(_safe_sequence(decision, self.tracker), stamp))
        compute = time.perf_counter() - t0
        self.last_cpu_s = time.thread_time() - cpu0  # this thread's CPU time: the cycle's cost without preemption
        self._account(decision, compute)
        self._publish_selected(decision, stamp)
        self._publish_markers(decision, stamp)
        self._publish_diagnostics(decision, ages, compute, jitter, stamp)
        self.last_decision = decision
        self.gc_policy.between_cycles()  # the command is out: the collection that is due runs in the idle time

    def _account(self, d: Decision, compute: float) -> None:
        s = self.stats
        s["cycles"] += 1
        s["missed_deadlines"] += compute > self.period
        s["stops"] += d.shield_status == "stop"
        s["shield_corrected"] += d.shield_status == "corrected"
        s["shield_fallback"] += d.shield_status == "fallback"
        s["governed"] += d.governed

    def _publish_selected(self, d: Decision, stamp) -> None:
        if d.chosen < 0 or d.chosen >= len(self.tracker.paths):
            return
        p = self.tracker.paths[d.chosen]
        if self._last_selected != p.id or self.stats["cycles"] % 10 == 0:
            self.pub_sel.publish(encode_path(p.xy, p.heading, stamp))
            self._last_selected = p.id

    def _publish_markers(self, d: Decision, stamp) -> None:
        m = Marker()
        m.header.frame_id, m.header.stamp = "map", stamp
        m.ns, m.id, m.type, m.action = "shield_horizon", 0, Marker.LINE_STRIP, Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = 0.4
        color = {"pass": (0.1, 0.8, 0.1), "corrected": (1.0, 0.6, 0.0)}.get(d.shield_status, (0.9, 0.1, 0.1))
        m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=1.0)
        m.points = [Point(x=float(x), y=float(y), z=0.2) for x, y in d.horizon[:, :2] if math.isfinite(x + y)]
        self.pub_markers.publish(MarkerArray(markers=[m]))

    def _publish_diagnostics(self, d: Decision, ages: dict, compute: float, jitter, stamp) -> None:
        st = DiagnosticStatus()
        st.name = f"{self.get_name()}: tracker"
        st.hardware_id = "idc"
        if d.shield_status == "stop":
            st.level, st.message = DiagnosticStatus.ERROR, f"controlled stop: {d.stop_reason}"
        elif d.shield_status == "fallback":
            st.level, st.message = DiagnosticStatus.WARN, "shield found no safe action: emergency braking"
        else:
            st.level, st.message = DiagnosticStatus.OK, f"tracking {d.chosen_id}"
        kv = {
            "task": self.task,
            "selected": d.chosen_id,
            "values": " ".join(f"{v:.4g}" for v in d.values),
            "shield": d.shield_status,
            "governed": str(d.governed),
            "command": f"{d.command[0]:.4f} rad, {d.command[1]:.3f} m/s^2",
            "raw_action": f"{d.raw_action[0]:.4f} rad, {d.raw_action[1]:.3f} m/s^2",
            "compute_ms": f"{compute * 1e3:.3f}",
            "cpu_ms": f"{self.last_cpu_s * 1e3:.3f}",
            "jitter_ms": "" if jitter is None else f"{jitter * 1e3:.3f}",
        }
        kv.update({f"age_{k}_s": f"{v:.3f}" for k, v in ages.items()})
        kv.update({k: str(v) for k, v in self.stats.items()})
        kv.update({f"refused_{k}": str(v) for k, v in self.refused.items()})
        kv["last_refusal"] = self.last_refusal
        kv.update({f"input_{k}": str(v) for k, v in self.tracker.input_counts.items()})
        kv.update({k: f"{v:.3f}" if isinstance(v, float) else str(v) for k, v in self.gc_policy.diagnostics().items()})
        st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        self.pub_diag.publish(DiagnosticArray(header=_header(stamp), status=[st]))


def _header(stamp):
    from std_msgs.msg import Header

    return Header(stamp=stamp)


def main(args: list[str] | None = None) -> int:
    return run_node(TrackerNode, "tracker", args, refused=(CheckpointError,))


if __name__ == "__main__":
    sys.exit(main())
