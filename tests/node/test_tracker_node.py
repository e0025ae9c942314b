"""The tracker node with real rclpy: 10 Hz commands, stale input -> stop, task switch, bad checkpoint refused."""

import gc
import math
import time
import uuid

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from idc_control.msgs import decode_command
from idc_planning.planner_node import PlannerNode
from node_fixtures import Feeder, collect, models, spin_each, stop_spinning  # noqa: F401 - models: a fixture

pytestmark = pytest.mark.ros
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def graph(models):
    from idc_control.tracker_node import TrackerNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/t{uuid.uuid4().hex[:8]}"
    planner = PlannerNode(context=ctx, namespace=ns)
    tracker = TrackerNode(
        context=ctx,
        namespace=ns,
        parameter_overrides=[
            rclpy.parameter.Parameter("models_dir", value=str(models)),
            rclpy.parameter.Parameter("ego_timeout_s", value=0.3),
        ],
    )
    io = rclpy.create_node("test_io", context=ctx, namespace=ns)
    nodes = (planner, tracker, io)
    spinning = spin_each(ctx, nodes)
    yield ns, tracker, io
    stop_spinning(ctx, nodes, *spinning)
    assert gc.isenabled()  # the node gave the process-wide collector back when it was destroyed


def test_commands_at_10hz_then_stop_on_stale_ego(graph):
    ns, tracker, io = graph
    cmds = collect(io, "idc/control_cmd", JointTrajectory)
    diags = collect(io, "/diagnostics", DiagnosticArray, 10)
    feed = Feeder(io)
    try:
        # wait for steady state: the tracker runs on real inputs (not the startup stop); first-time imports
        # and the first candidate decode stall a fresh process for up to about a second
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any(d.status[0].level == DiagnosticStatus.OK for _, d in diags[-3:]):
            time.sleep(0.1)
        assert any(d.status[0].level == DiagnosticStatus.OK for _, d in diags[-3:]), [
            d.status[0].message for _, d in diags[-5:]
        ]
        time.sleep(2.0)
        t_cut = time.monotonic()
        window = [t for t, _ in cmds if t_cut - 1.5 <= t <= t_cut]
        assert 13 <= len(window) <= 17  # 10 Hz over 1.5 s
        # no garbage collection inside a cycle: the start-up heap is frozen, collections run between cycles
        assert not gc.isenabled()
        kv = {v.key: v.value for v in diags[-1][1].status[0].values}
        assert kv["gc_in_cycle"] == "0" and int(kv["gc_between"]) > 0, kv
        for _, m in cmds:
            seq = decode_command(m)
            assert np.all(np.isfinite(seq)) and np.all(np.abs(seq[:, 0]) <= 0.4) and np.all(seq[:, 1] >= -3.0)
            assert np.all(seq[:, 1] <= 1.5)
        feed.send_ego = False
        time.sleep(0.8)
        late = [(t, decode_command(m)[0]) for t, m in cmds if t > t_cut + 0.3 + 0.1 + 0.05]
        assert late and all(u[1] == pytest.approx(-3.0) for _, u in late)  # strongest braking
        errors = [d for t, d in diags if t > t_cut + 0.45 and d.status[0].level == DiagnosticStatus.ERROR]
        assert errors and "ego stale" in errors[-1].status[0].message
    finally:
        feed.stop = True


def test_task_change_switches_checkpoint_and_candidates(graph):
    ns, tracker, io = graph
    feed = Feeder(io)
    task_pub = io.create_publisher(String, "idc/task", LATCHED)
    try:
        time.sleep(1.5)
        assert tracker.task == "left" and tracker.tracker.paths[0].id.startswith("left:")
        feed.ego = np.array([9.375, -45.0, 0.0, 0.0, math.pi / 2, 0.0])
        task_pub.publish(String(data="right"))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (
            tracker.tracker.paths and tracker.tracker.paths[0].id.startswith("right:")
        ):
            time.sleep(0.1)
        assert tracker.task == "right" and tracker.tracker.ctx.task == "right"
        assert all(p.id.startswith("right:") for p in tracker.tracker.paths)
        time.sleep(0.5)
        assert tracker.last_decision.chosen_id.startswith("right:")
        task_pub.publish(String(data="u-turn"))  # unknown task: refused, nothing changes
        time.sleep(0.5)
        assert tracker.task == "right"
    finally:
        feed.stop = True


def test_mismatched_checkpoint_is_refused(models, tmp_path):
    from idc_control.tracker_node import TrackerNode

    (tmp_path / "left.pt").write_bytes((models / "right.pt").read_bytes())  # right-turn weights as "left"
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(Exception, match="trained for task 'right'"):
            TrackerNode(
                context=ctx,
                namespace=f"/t{uuid.uuid4().hex[:8]}",
                parameter_overrides=[rclpy.parameter.Parameter("models_dir", value=str(tmp_path))],
            )
    finally:
        rclpy.shutdown(context=ctx)
