"""The ``planner`` node over real DDS (localhost only): latched candidates and markers, task switching.

Every test runs the node in a namespace of its own, so that other processes on the same ROS domain
(another test run, a running stack) cannot answer in its place; the topic names without namespace are
checked separately.
"""

from __future__ import annotations

import os
import threading
import time
import uuid

import numpy as np
import pytest

from conftest import SCENARIO_DIR

rclpy = pytest.importorskip("rclpy")

from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import MultiDOFJointTrajectory  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from idc_planning.path_msgs import common_resample, decode_candidates  # noqa: E402
from idc_planning.planner import PlannerSettings, SpeedProfile, pregenerated_paths  # noqa: E402
from idc_planning.planner_node import PlannerNode  # noqa: E402
from idc_planning.scenario import load_scenario, wrap_angle  # noqa: E402
from idc_planning.settings import SettingsError  # noqa: E402

pytestmark = pytest.mark.ros

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
SCENARIO_FILE = str(SCENARIO_DIR / "crossroad.yaml")


def test_environment_keeps_dds_local():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert os.environ["ROS_DOMAIN_ID"].isdigit()


class Inbox:
    """Thread-safe list of received messages with a blocking wait."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.messages: list = []

    def __call__(self, msg) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def wait_for(self, count: int, timeout: float = 10.0) -> list:
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.messages) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"expected {count} messages within {timeout} s, got {len(self.messages)}")
                self._cond.wait(left)
            return list(self.messages)


@pytest.fixture
def ros():
    """A private rclpy context with a spinning MultiThreadedExecutor; shut down cleanly afterwards."""
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    executor = MultiThreadedExecutor(num_threads=2, context=ctx)
    thread = threading.Thread(target=executor.spin, daemon=True)
    nodes = []

    class Env:
        context = ctx
        namespace = f"/idc_test_{os.getpid()}_{uuid.uuid4().hex[:6]}"

        @staticmethod
        def add(node):
            nodes.append(node)
            executor.add_node(node)
            return node

        @staticmethod
        def executor_alive() -> bool:
            return thread.is_alive()

    thread.start()
    try:
        yield Env
    finally:
        executor.shutdown(timeout_sec=5.0)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        thread.join(timeout=5.0)
        assert not thread.is_alive(), "executor thread did not stop"


def start_planner(ros, **params) -> PlannerNode:
    overrides = [Parameter("scenario_file", value=SCENARIO_FILE)]
    overrides += [Parameter(k.replace("__", "."), value=v) for k, v in params.items()]
    return ros.add(PlannerNode(context=ros.context, namespace=ros.namespace, parameter_overrides=overrides))


def expected_candidates(task: str, settings: PlannerSettings = PlannerSettings()):
    return common_resample(pregenerated_paths(load_scenario(SCENARIO_FILE), task, settings))


def assert_same_candidates(decoded, expected):
    assert [p.id for p in decoded] == [p.id for p in expected]
    for d, e in zip(decoded, expected):
        assert d.n == e.n
        np.testing.assert_allclose(d.xy, e.xy, rtol=0, atol=1e-9)
        np.testing.assert_allclose(wrap_angle(d.heading - e.heading), 0.0, atol=1e-6)
        np.testing.assert_allclose(d.speed, e.speed, rtol=0, atol=1e-12)


def test_topic_names_without_namespace():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = PlannerNode(context=ctx, parameter_overrides=[Parameter("scenario_file", value=SCENARIO_FILE)])
        try:
            assert node.pub_paths.topic_name == "/idc/candidate_paths"
            assert node.pub_markers.topic_name == "/idc/candidate_paths/markers"
            subs = {t: types for t, types in node.get_subscriber_names_and_types_by_node("planner", "/")}
            assert subs.get("/idc/task") == ["std_msgs/msg/String"]
            qos = node.pub_paths.qos_profile
            assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
            assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.depth == 1
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_latched_candidates_markers_and_task_switch(ros):
    planner = start_planner(ros, task="left")
    assert planner.task == "left"
    time.sleep(1.0)  # the planner has published long before anyone listens

    probe = ros.add(rclpy.create_node("probe", context=ros.context, namespace=ros.namespace))
    paths_inbox, markers_inbox = Inbox(), Inbox()
    probe.create_subscription(MultiDOFJointTrajectory, f"{ros.namespace}/idc/candidate_paths", paths_inbox, LATCHED)
    probe.create_subscription(MarkerArray, f"{ros.namespace}/idc/candidate_paths/markers", markers_inbox, LATCHED)

    # the late subscriber gets the latched message: the left task's candidates
    msg = paths_inbox.wait_for(1)[0]
    assert msg.header.frame_id == "map"
    left = expected_candidates("left")
    assert list(msg.joint_names) == [p.id for p in left] == ["left:west_out_0", "left:west_out_1", "left:west_out_2"]
    assert all(len(pt.transforms) == 3 and len(pt.velocities) == 3 for pt in msg.points)
    assert_same_candidates(decode_candidates(msg), left)

    markers = markers_inbox.wait_for(1)[0].markers
    assert markers[0].action == Marker.DELETEALL
    strips = [m for m in markers if m.type == Marker.LINE_STRIP]
    labels = [m.text for m in markers if m.type == Marker.TEXT_VIEW_FACING]
    assert len(strips) == 3 and labels == [p.id for p in left]
    assert all(m.header.frame_id == "map" for m in markers)
    np.testing.assert_allclose([strips[0].points[0].x, strips[0].points[0].y], left[0].xy[0], atol=1e-9)

    # a task switch on /idc/task republishes
    task_pub = probe.create_publisher(String, f"{ros.namespace}/idc/task", LATCHED)
    task_pub.publish(String(data="right"))
    msgs = paths_inbox.wait_for(2)
    right = expected_candidates("right")
    assert list(msgs[1].joint_names) == [p.id for p in right]
    assert_same_candidates(decode_candidates(msgs[1]), right)
    assert markers_inbox.wait_for(2)[1].markers[-1].text == right[-1].id
    assert planner.task == "right"

    # an unknown task is ignored: no crash, no new candidates
    task_pub.publish(String(data="u-turn"))
    time.sleep(1.0)
    assert len(paths_inbox.messages) == 2
    assert planner.task == "right"
    assert ros.executor_alive()

    # the node still serves: the same task again is no change, a valid one (with spaces) switches
    task_pub.publish(String(data="right"))
    task_pub.publish(String(data=" straight \n"))
    msgs = paths_inbox.wait_for(3)
    assert list(msgs[2].joint_names) == [p.id for p in expected_candidates("straight")]
    time.sleep(0.3)
    assert len(paths_inbox.messages) == 3


def test_parameters_reach_the_planner(ros):
    planner = start_planner(ros, task="straight", point_spacing_m=0.5, lead_in_m=20.0, speed__junction_mps=5.0)
    expected = PlannerSettings(point_spacing_m=0.5, lead_in_m=20.0, speed=SpeedProfile(junction_mps=5.0))
    assert planner.settings == expected
    probe = ros.add(rclpy.create_node("probe", context=ros.context, namespace=ros.namespace))
    inbox = Inbox()
    probe.create_subscription(MultiDOFJointTrajectory, f"{ros.namespace}/idc/candidate_paths", inbox, LATCHED)
    decoded = decode_candidates(inbox.wait_for(1)[0])
    assert_same_candidates(decoded, expected_candidates("straight", expected))
    assert {5.0, 8.0} == set(np.unique(decoded[0].speed))


def test_parameter_descriptors_carry_ranges():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = PlannerNode(context=ctx, parameter_overrides=[Parameter("scenario_file", value=SCENARIO_FILE)])
        try:
            ranges = {
                name: node.describe_parameter(name).floating_point_range
                for name in ("point_spacing_m", "lead_in_m", "speed.default_mps", "speed.junction_mps")
            }
            # point_spacing_m is bounded by gt=0.005 (exclusive) and le=2.0
            assert [(r.from_value, r.to_value) for r in ranges["point_spacing_m"]] == [(0.005, 2.0)]
            assert [(r.from_value, r.to_value) for r in ranges["lead_in_m"]] == [(0.0, 500.0)]
            assert [(r.from_value, r.to_value) for r in ranges["speed.default_mps"]] == [(0.0, 30.0)]
            assert list(ranges["speed.junction_mps"]) == []  # optional: negative means "not set"
            assert "not set" in node.describe_parameter("speed.junction_mps").description
            assert "pregenerated" in node.describe_parameter("mode").additional_constraints
            # a runtime change is refused, inside the range too: the settings are read at start-up only
            for value in (5.0, 0.5):
                result = node.set_parameters([Parameter("point_spacing_m", value=value)])[0]
                assert not result.successful and "read-only" in result.reason
            assert node.get_parameter("point_spacing_m").value == 0.1 and node.settings.point_spacing_m == 0.1
            assert node.refused["parameters"] == 2
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_bad_parameters_are_refused():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(KeyError, match="unknown task 'u-turn'"):
            PlannerNode(
                context=ctx,
                parameter_overrides=[
                    Parameter("scenario_file", value=SCENARIO_FILE),
                    Parameter("task", value="u-turn"),
                ],
            )
        with pytest.raises(SettingsError) as exc:
            PlannerNode(
                context=ctx,
                parameter_overrides=[
                    Parameter("scenario_file", value=SCENARIO_FILE),
                    Parameter("mode", value="offline"),
                ],
            )
        assert "parameters of node planner" in str(exc.value) and exc.value.key == "mode"
        with pytest.raises(SettingsError) as exc:  # inside the ROS range, on the exclusive bound
            PlannerNode(
                context=ctx,
                parameter_overrides=[
                    Parameter("scenario_file", value=SCENARIO_FILE),
                    Parameter("point_spacing_m", value=0.005),
                ],
            )
        assert exc.value.key == "point_spacing_m" and "> 0.005" in str(exc.value)
        with pytest.raises(rclpy.exceptions.InvalidParameterValueException):
            PlannerNode(
                context=ctx,
                parameter_overrides=[
                    Parameter("scenario_file", value=SCENARIO_FILE),
                    Parameter("point_spacing_m", value=5.0),
                ],
            )
        with pytest.raises(FileNotFoundError):
            PlannerNode(context=ctx, parameter_overrides=[Parameter("scenario_file", value="nowhere.yaml")])
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize(
    "arg, expected",
    [
        ("lead_in_m:=600.0", "lead_in_m"),  # outside the ROS range: refused by rclpy at declaration
        ("point_spacing_m:=0.005", "point_spacing_m"),  # inside the ROS range, refused by the settings
        ("task:=u-turn", "unknown task 'u-turn'"),
    ],
)
def test_main_reports_bad_parameters_without_traceback(capsys, arg, expected):
    from idc_planning.planner_node import main

    try:
        rc = main(["planner", "--ros-args", "-p", f"scenario_file:={SCENARIO_FILE}", "-p", arg])
    finally:
        rclpy.try_shutdown()  # the default context main() initialised, whatever happened
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith("planner: cannot start: ") and expected in err, err


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_node_process_stops_cleanly_on_a_signal(sig):
    """ros2 launch and systemd stop nodes with SIGINT/SIGTERM: the node's spin loop must end, exit code 0."""
    import signal
    import subprocess
    import sys

    ns = f"/sig{uuid.uuid4().hex[:8]}"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "idc_planning.planner_node",
            "--ros-args",
            "-r",
            f"__ns:={ns}",
            "-p",
            f"scenario_file:={SCENARIO_FILE}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # started (its last constructor line is logged; on a loaded host that takes more than 4 s), then spinning
        seen: list[str] = []
        while not any("planner: scenario" in line for line in seen[-1:]):
            seen.append(p.stderr.readline())
            assert seen[-1] or p.poll() is None, "".join(seen)
        time.sleep(1.0)
        assert p.poll() is None, p.stderr.read()
        p.send_signal(getattr(signal, sig))
        assert p.wait(timeout=10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_realtime_planner_does_not_plan_from_a_stale_or_future_ego_stamp(ros):
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from nav_msgs.msg import Odometry

    planner = start_planner(ros, task="left", mode="realtime", replan_period_s=0.1)
    probe = ros.add(rclpy.create_node("probe", context=ros.context, namespace=ros.namespace))
    paths, diags = Inbox(), Inbox()
    probe.create_subscription(MultiDOFJointTrajectory, f"{ros.namespace}/idc/candidate_paths", paths, LATCHED)
    probe.create_subscription(DiagnosticArray, "/diagnostics", diags, 50)
    ego_pub = probe.create_publisher(Odometry, f"{ros.namespace}/idc/ego_state", 1)
    clock = probe.get_clock()

    def ego(offset_ns: int) -> Odometry:
        msg = Odometry()
        t = clock.now().nanoseconds + offset_ns
        msg.header.stamp = Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
        msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.orientation.w = 1.875, -45.0, 1.0
        msg.pose.pose.orientation.z = 0.0
        return msg

    def stamp_of(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def publish_for(seconds: float, offset_ns: int) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ego_pub.publish(ego(offset_ns))
            time.sleep(0.05)

    publish_for(1.0, 0)
    assert len(paths.wait_for(1)) >= 1  # fresh ego states: the realtime planner replans
    for offset_ns, expected in ((-3600 * 10**9, "s old (timeout 1.000 s)"), (3600 * 10**9, "s ahead of the clock")):
        refused = planner.refused["stamp_ego"]
        start = len(diags.messages)  # only this offset's diagnostics (a fresh state may arrive late, and be refused)
        deadline = time.monotonic() + 10.0
        while planner.refused["stamp_ego"] == refused and time.monotonic() < deadline:
            publish_for(0.1, offset_ns)
        assert planner.refused["stamp_ego"] > refused

        def refusals(expected: str = expected, start: int = start) -> list:
            return [
                m
                for m in list(diags.messages)[start:]
                if m.status[0].name.endswith(": planner")
                and m.status[0].level == DiagnosticStatus.ERROR
                and expected in m.status[0].message
            ]

        deadline = time.monotonic() + 10.0  # the refusal's diagnostics may lag on a loaded host
        while not refusals() and time.monotonic() < deadline:
            publish_for(0.2, offset_ns)
        publish_for(0.5, offset_ns)
        errors = refusals()
        assert errors and errors[0].status[0].message.startswith("refused: ego stamp "), [
            m.status[0].message for m in diags.messages[-5:]
        ]
        # by the planner's clock, nothing was published after it refused the first of those ego states
        # (the stamps, not arrival counts: deliveries can lag on a loaded host)
        t_refused = stamp_of(errors[0])
        n = len(paths.messages)
        assert all(stamp_of(m) < t_refused for m in paths.messages)
        deadline = time.monotonic() + 10.0
        while len(paths.messages) == n and time.monotonic() < deadline:
            publish_for(0.1, 0)
        assert len(paths.messages) > n  # fresh again: planning resumes
    assert planner.refused["stamp_ego"] >= 2
