"""Attacks on the planner and tracker nodes from the ROS domain, against real nodes over DDS (localhost).

A second participant (its own rclpy context, as a second process would have) tries to change parameters
through the nodes' parameter services, and publishes inputs with stamps from 1970, an hour old and an hour
ahead; parameter files with unknown keys and nodes under a namespace show that nothing is ignored silently.
Every attack must fail, with its refusal counted and named on ``/diagnostics``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory

from conftest import REPO, SCENARIO_DIR
from idc_control.msgs import decode_command
from idc_planning.path_msgs import encode_candidates
from idc_planning.planner import plan
from idc_planning.planner_node import PlannerNode
from idc_planning.scenario import load_scenario
from node_fixtures import Feeder, collect, models, spin_each, stop_spinning  # noqa: F401 - models: a fixture

pytestmark = pytest.mark.ros
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
SCENARIO_FILE = str(SCENARIO_DIR / "crossroad.yaml")
HOUR_NS = 3600 * 1_000_000_000


def _time(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _kv(diag: DiagnosticArray) -> dict[str, str]:
    return {v.key: v.value for v in diag.status[0].values}


class Attacker:
    """A participant of its own on the domain: a node in a separate rclpy context, spinning in a thread."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f"attacker_{uuid.uuid4().hex[:6]}", context=self.ctx)
        self.spinning = spin_each(self.ctx, [self.node])

    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        client = self.node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout), f"no service {name}"
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert future.done(), f"{name}: no answer"
        return future.result()

    def set_parameters(self, node_fqn: str, params: list[Parameter]) -> list:
        req = SetParameters.Request(parameters=[p.to_parameter_msg() for p in params])
        return list(self.call(SetParameters, f"{node_fqn}/set_parameters", req).results)

    def set_parameters_atomically(self, node_fqn: str, params: list[Parameter]):
        req = SetParametersAtomically.Request(parameters=[p.to_parameter_msg() for p in params])
        return self.call(SetParametersAtomically, f"{node_fqn}/set_parameters_atomically", req).result

    def close(self) -> None:
        stop_spinning(self.ctx, [self.node], *self.spinning)


@pytest.fixture(scope="module")
def stack(models):
    """Planner and tracker in a namespace of their own, an input node, and an attacker participant."""
    from idc_control.tracker_node import TrackerNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/atk{uuid.uuid4().hex[:8]}"
    planner = PlannerNode(
        context=ctx, namespace=ns, parameter_overrides=[Parameter("scenario_file", value=SCENARIO_FILE)]
    )
    tracker = TrackerNode(context=ctx, namespace=ns, parameter_overrides=[Parameter("models_dir", value=str(models))])
    io = rclpy.create_node("test_io", context=ctx, namespace=ns)
    nodes = (planner, tracker, io)
    spinning = spin_each(ctx, nodes)
    attacker = Attacker()
    feed = Feeder(io)
    diags = collect(io, "/diagnostics", DiagnosticArray, QoSProfile(depth=50))
    cmds = collect(io, "idc/control_cmd", JointTrajectory)
    try:
        yield ns, planner, tracker, io, attacker, feed, diags, cmds
    finally:
        feed.stop = True
        feed.th.join(timeout=2)
        attacker.close()
        stop_spinning(ctx, nodes, *spinning)


def _tracker_diags(diags, since: float) -> list[DiagnosticArray]:
    return [d for t, d in diags if t >= since and d.status and d.status[0].name.endswith(": tracker")]


def _wait_for(diags, predicate, timeout: float = 10.0, what: str = "") -> DiagnosticArray:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        for d in reversed(_tracker_diags(diags, start)):
            if predicate(d):
                return d
        time.sleep(0.05)
    seen = [d.status[0].message for d in _tracker_diags(diags, start)[-3:]]
    raise AssertionError(f"no tracker diagnostic {what} within {timeout} s; last: {seen}")


def _ok(d: DiagnosticArray) -> bool:
    return d.status[0].level == DiagnosticStatus.OK


# ---------------------------------------------------------------------------------------- parameters


TRACKER_ATTACKS = [
    Parameter("models_dir", value="/some/dir"),
    Parameter("checkpoint_pattern", value="../../../tmp/{task}.pt"),
    Parameter("scenario_file", value="/tmp/evil.yaml"),
    Parameter("hysteresis", value=0.5),  # a start-up setting: must not answer successful and change nothing
    Parameter("shield_enabled", value=False),
    Parameter("shield.steps", value=3),
    Parameter("ego_timeout_s", value=5.0),
    Parameter("use_sim_time", value=True),  # would hand the node's clock to whoever publishes /clock
    Parameter("shield.stepz", value=3),  # not declared
]


def test_set_parameters_from_another_participant_is_refused(stack, models):
    ns, _, tracker, _, attacker, _, diags, _ = stack
    fqn = f"{ns}/tracker"
    before = {p.name: tracker.get_parameter(p.name).value for p in TRACKER_ATTACKS if tracker.has_parameter(p.name)}
    settings, refused0 = tracker.settings, tracker.refused["parameters"]

    results = attacker.set_parameters(fqn, TRACKER_ATTACKS)
    assert [r.successful for r in results] == [False] * len(TRACKER_ATTACKS), [r.reason for r in results]
    by_name = dict(zip((p.name for p in TRACKER_ATTACKS), results))
    assert "read-only" in by_name["models_dir"].reason
    assert "read at start-up only" in by_name["use_sim_time"].reason
    atomic = attacker.set_parameters_atomically(
        fqn, [Parameter("hysteresis", value=0.3), Parameter("rate_hz", value=50.0)]
    )
    assert not atomic.successful
    deleted = attacker.set_parameters(fqn, [Parameter("models_dir")])  # NOT_SET: what `ros2 param delete` sends
    assert not deleted[0].successful

    assert {name: tracker.get_parameter(name).value for name in before} == before
    assert tracker.get_parameter("models_dir").value == str(models)
    assert tracker.settings is settings and tracker.settings.hysteresis == 0.1
    assert not tracker.get_clock().ros_time_is_active  # still the wall clock
    assert tracker.refused["parameters"] == refused0 + len(TRACKER_ATTACKS) + 2 + 1
    _wait_for(
        diags,
        lambda d: int(_kv(d)["refused_parameters"]) == refused0 + len(TRACKER_ATTACKS) + 3,
        what="counting the refused parameters",
    )
    assert tracker.last_refused["parameters"] == "set_parameters models_dir: refused"  # the delete, last


def test_every_declared_parameter_is_read_only(stack):
    _, planner, tracker, _, _, _, _, _ = stack
    for node in (tracker, planner):
        names = [n for n in node.list_parameters([], 0).names if n != "use_sim_time"]
        assert len(names) > 10
        writable = [n for n, d in zip(names, node.describe_parameters(names)) if not d.read_only]
        assert writable == [], f"{node.get_name()}: {writable}"


def test_planner_parameters_are_refused_too(stack):
    ns, planner, _, _, attacker, _, _, _ = stack
    settings = planner.settings
    results = attacker.set_parameters(
        f"{ns}/planner",
        [
            Parameter("scenario_file", value="/tmp/evil.yaml"),
            Parameter("lead_in_m", value=10.0),
            Parameter("use_sim_time", value=True),
        ],
    )
    assert [r.successful for r in results] == [False, False, False]
    assert planner.settings is settings and planner.get_parameter("scenario_file").value == SCENARIO_FILE
    assert planner.refused["parameters"] >= 3


# ---------------------------------------------------------------------------------------- stamps


@pytest.mark.parametrize("name", ["ego", "vehicles", "lights"])
@pytest.mark.parametrize(
    "kind, expected",
    [
        ("1970", r"stamp 0\.000 s \(1970-01-01T00:00:00\.000Z\) is 17\d{8}\.\d{3} s old \(timeout "),
        ("hour_old", r" is 36\d\d\.\d{3} s old \(timeout "),
        ("hour_ahead", r" is (3599|3600)\.\d{3} s ahead of the clock \(tolerance 0\.100 s\)"),
    ],
)
def test_inputs_stamped_in_1970_an_hour_old_or_ahead_give_the_controlled_stop(stack, name, kind, expected):
    ns, _, tracker, io, _, feed, diags, cmds = stack
    clock = io.get_clock()
    bad = {
        "1970": lambda: Time(sec=0, nanosec=0),
        "hour_old": lambda: _time(clock.now().nanoseconds - HOUR_NS),
        "hour_ahead": lambda: _time(clock.now().nanoseconds + HOUR_NS),
    }[kind]
    feed.stamp.clear()
    _wait_for(diags, _ok, timeout=15.0, what="OK on fresh inputs")
    refused0 = tracker.refused[f"stamp_{name}"]

    feed.stamp[name] = bad
    d = _wait_for(
        diags,
        lambda d: d.status[0].level == DiagnosticStatus.ERROR and f"{name} stale: {name} stamp" in d.status[0].message,
        what=f"ERROR naming the {name} stamp",
    )
    message = d.status[0].message
    assert message.startswith("controlled stop: ") and re.search(expected, message), message
    t_err = time.monotonic()
    time.sleep(0.35)
    late = [decode_command(m)[0] for t, m in cmds if t > t_err]
    assert late and all(u[1] == pytest.approx(-3.0) for u in late)  # the controlled stop: strongest braking
    kv = _kv(_tracker_diags(diags, t_err)[-1])
    assert int(kv[f"refused_stamp_{name}"]) > refused0 and "stamp" in kv["last_refusal"]
    assert re.search(expected, tracker.last_refused[f"stamp_{name}"])
    feed.stamp.clear()
    _wait_for(diags, _ok, what="OK again once the stamps are fresh")


def test_candidate_paths_stamped_ahead_are_refused(stack):
    ns, _, tracker, io, attacker, feed, diags, _ = stack
    feed.stamp.clear()
    _wait_for(diags, _ok, timeout=15.0, what="OK on fresh inputs")
    paths = plan(load_scenario(SCENARIO_FILE), "left")
    pub = attacker.node.create_publisher(MultiDOFJointTrajectory, f"{ns}/idc/candidate_paths", LATCHED)
    kept, refused0 = tracker.inputs["paths"].stamp_ns, tracker.refused["stamp_paths"]
    now_ns = attacker.node.get_clock().now().nanoseconds
    pub.publish(encode_candidates(paths, _time(now_ns + HOUR_NS)))
    deadline = time.monotonic() + 5.0
    while tracker.refused["stamp_paths"] == refused0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert tracker.refused["stamp_paths"] == refused0 + 1
    assert tracker.inputs["paths"].stamp_ns == kept  # the planner's candidates stay
    assert re.match(
        r"candidate paths stamp \S+ s \(\S+\) is 3\d{3}\.\d{3} s ahead of the clock",
        tracker.last_refused["stamp_paths"],
    )
    pub.publish(encode_candidates(paths, _time(now_ns)))  # the same message stamped now is taken
    deadline = time.monotonic() + 5.0
    while tracker.inputs["paths"].stamp_ns == kept and time.monotonic() < deadline:
        time.sleep(0.05)
    assert tracker.inputs["paths"].stamp_ns == now_ns
    attacker.node.destroy_publisher(pub)


def test_oversized_task_name_is_refused(stack):
    ns, _, tracker, _, attacker, _, _, _ = stack
    pub = attacker.node.create_publisher(String, f"{ns}/idc/task", LATCHED)
    refused0, task = tracker.refused["task"], tracker.task
    pub.publish(String(data="left" + " " * 10_000 + "x"))
    deadline = time.monotonic() + 5.0
    while tracker.refused["task"] == refused0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert tracker.refused["task"] == refused0 + 1 and tracker.task == task
    attacker.node.destroy_publisher(pub)


def test_core_input_counters_are_on_the_diagnostics(stack):
    """A standing car ahead whose speed is NaN: the core keeps it (standing) and counts it; the node shows it."""
    from idc_control.situation import VehicleArrays

    _, _, _, _, _, feed, diags, _ = stack
    feed.stamp.clear()
    feed.vehicles = VehicleArrays(
        np.array([1.875]),
        np.array([-25.0]),
        np.array([np.pi / 2]),
        np.array([np.nan]),
        np.array([-1]),
        np.array([4.8]),
        np.array([1.8]),
        ["v0"],
    )
    try:
        d = _wait_for(
            diags, lambda d: int(_kv(d).get("input_bad_speed", "0")) > 0, timeout=15.0, what="counting the NaN speed"
        )
        assert d.status[0].level != DiagnosticStatus.ERROR
    finally:
        feed.vehicles = None


def test_command_stamps_come_from_the_trackers_clock(stack):
    _, _, tracker, io, _, _, _, cmds = stack
    time.sleep(0.3)
    t_ns = io.get_clock().now().nanoseconds
    stamp = cmds[-1][1].header.stamp
    assert abs(stamp.sec * 1_000_000_000 + stamp.nanosec - t_ns) < 1_000_000_000


# ---------------------------------------------------------------------------------------- parameter files


def _shipped(name: str) -> str:
    return (REPO / "config" / name).read_text()


def _with(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def test_tracker_refuses_to_start_on_an_unknown_key(tmp_path, models, capsys):
    from idc_control.tracker_node import main

    f = tmp_path / "tracker.yaml"
    f.write_text(_with(_shipped("tracker.yaml"), "    shield:\n", "    shield:\n      stepz: 3\n"))
    try:
        rc = main(
            [
                "tracker",
                "--ros-args",
                "-r",
                f"__ns:=/u{uuid.uuid4().hex[:8]}",
                "--params-file",
                str(f),
                "-p",
                f"models_dir:={models}",
            ]
        )
    finally:
        rclpy.try_shutdown()
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert err.startswith("tracker: cannot start: ") and "shield.stepz: unknown parameter" in err, err
    assert len(err.splitlines()) == 1


def test_planner_process_refuses_to_start_on_an_unknown_key(tmp_path):
    f = tmp_path / "planner.yaml"
    f.write_text(_with(_shipped("planner.yaml"), "    speed:\n", "    speed:\n      default_mpz: 3.0\n"))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "idc_planning.planner_node",
            "--ros-args",
            "-r",
            f"__ns:=/u{uuid.uuid4().hex[:8]}",
            "--params-file",
            str(f),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("planner: cannot start: "), p.stderr
    assert "speed.default_mpz: unknown parameter" in lines[0]


def test_unknown_command_line_parameter_is_refused(capsys):
    from idc_planning.planner_node import main

    try:
        rc = main(["planner", "--ros-args", "-p", f"scenario_file:={SCENARIO_FILE}", "-p", "lead_inn_m:=20.0"])
    finally:
        rclpy.try_shutdown()
    err = capsys.readouterr().err
    assert rc == 1 and "lead_inn_m: unknown parameter" in err, err


def _node_in_namespace(factory, ns: str, params_file, **kwargs):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=["--ros-args", "-r", f"__ns:={ns}", "--params-file", str(params_file)])
    return ctx, factory(context=ctx, **kwargs)


def test_nodes_under_a_namespace_read_their_files(tmp_path, models):
    from idc_control.tracker_node import TrackerNode

    ns = f"/car1_{uuid.uuid4().hex[:6]}"
    planner_file = tmp_path / "planner.yaml"
    planner_file.write_text(_with(_shipped("planner.yaml"), "lead_in_m: 40.0", "lead_in_m: 25.0"))
    tracker_file = tmp_path / "tracker.yaml"
    tracker_file.write_text(
        _with(
            _with(_shipped("tracker.yaml"), "hysteresis: 0.1 ", "hysteresis: 0.25"),
            "models_dir: models ",
            f"models_dir: {models}",
        )
    )
    ctx, planner = _node_in_namespace(PlannerNode, ns, planner_file)
    try:
        assert planner.get_namespace() == ns and planner.settings.lead_in_m == 25.0
    finally:
        planner.destroy_node()
        rclpy.shutdown(context=ctx)
    ctx, tracker = _node_in_namespace(TrackerNode, ns, tracker_file)
    try:
        assert tracker.get_namespace() == ns and tracker.settings.hysteresis == 0.25
        assert tracker.get_parameter("models_dir").value == str(models)
    finally:
        tracker.destroy_node()
        rclpy.shutdown(context=ctx)

    # what the node-named header did: under a namespace the section is not the node's, and is ignored
    old_style = tmp_path / "old.yaml"
    old_style.write_text(_with(planner_file.read_text(), "/**:", "planner:"))
    ctx, planner = _node_in_namespace(PlannerNode, ns, old_style)
    try:
        assert planner.settings.lead_in_m == 40.0
    finally:
        planner.destroy_node()
        rclpy.shutdown(context=ctx)


def test_planner_process_under_a_namespace_serves_its_file(tmp_path):
    """``ros2 run`` as on the car: a separate process under a namespace; its parameters read over DDS."""
    ns = f"/car2_{uuid.uuid4().hex[:6]}"
    f = tmp_path / "planner.yaml"
    f.write_text(_with(_shipped("planner.yaml"), "point_spacing_m: 0.1 ", "point_spacing_m: 0.25"))
    p = subprocess.Popen(
        [sys.executable, "-m", "idc_planning.planner_node", "--ros-args", "-r", f"__ns:={ns}", "--params-file", str(f)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    attacker = Attacker()
    try:
        from rcl_interfaces.srv import GetParameters

        reply = attacker.call(
            GetParameters,
            f"{ns}/planner/get_parameters",
            GetParameters.Request(names=["point_spacing_m", "lead_in_m"]),
            timeout=30.0,
        )
        assert [v.double_value for v in reply.values] == [0.25, 40.0]
        refused = attacker.set_parameters(f"{ns}/planner", [Parameter("point_spacing_m", value=0.5)])
        assert not refused[0].successful
    finally:
        attacker.close()
        p.terminate()
        p.wait(timeout=10)
    assert p.returncode == 0, p.stderr.read()


def test_diagnostics_list_every_refusal_counter(stack):
    _, _, tracker, _, _, _, diags, _ = stack
    kv = _kv(_tracker_diags(diags, 0.0)[-1])
    for key in ("stamp_ego", "stamp_vehicles", "stamp_lights", "stamp_paths", "task", "paths", "parameters"):
        assert f"refused_{key}" in kv
    assert np.isfinite(float(kv["compute_ms"]))
