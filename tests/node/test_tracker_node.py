"""The tracker node with real rclpy: 10 Hz commands, stale input -> stop, task switch, bad checkpoint refused."""

import math
import threading
import time
import uuid

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from nav_msgs.msg import Odometry
from trajectory_msgs.msg import JointTrajectory

from idc_control.checkpoint import contract, save_checkpoint
from idc_control.msgs import decode_command, encode_ego_state, encode_lights, encode_vehicles
from idc_control.networks import Actor, Critic
from idc_control.situation import TaskContext, VehicleArrays
from idc_control.vehicle import ActionScaling, VehicleParams
from idc_planning.planner_node import PlannerNode
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

pytestmark = pytest.mark.ros
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained but contract-complete checkpoints for every task (the node logic does not need skill)."""
    sc = load_scenario(resolve_config("crossroad"))
    out = tmp_path_factory.mktemp("models")
    for task in sc.task_names:
        ctx = TaskContext(sc, task)
        torch_seed = hash(task) % 1000
        import torch

        torch.manual_seed(torch_seed)
        meta = contract(ctx, (64, 64), ActionScaling.from_vehicle(VehicleParams()))
        save_checkpoint(out / f"{task}.pt", Actor(ctx.layout.dim, (64, 64)), Critic(ctx.layout.dim, (64, 64)), meta)
    return out


@pytest.fixture
def graph(models):
    from idc_control.tracker_node import TrackerNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/t{uuid.uuid4().hex[:8]}"
    planner = PlannerNode(context=ctx, namespace=ns)
    tracker = TrackerNode(context=ctx, namespace=ns, parameter_overrides=[
        rclpy.parameter.Parameter("models_dir", value=str(models)),
        rclpy.parameter.Parameter("ego_timeout_s", value=0.3)])
    io = rclpy.create_node("test_io", context=ctx, namespace=ns)
    # one executor per node, as separate processes would have (rclpy's MultiThreadedExecutor over all
    # nodes delivers in bursts with pauses of up to a second: seen)
    executors, threads = [], []
    for n in (planner, tracker, io):
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(n)
        executors.append(ex)
        threads.append(threading.Thread(target=ex.spin, daemon=True))
        threads[-1].start()
    yield ns, tracker, io
    for ex in executors:
        ex.shutdown()
    for n in (planner, tracker, io):
        n.destroy_node()
    rclpy.shutdown(context=ctx)
    for th in threads:
        th.join(timeout=5)


class Feeder:
    """Publishes ego state (a car at standstill on the left-turn lane), vehicles and lights at 20 Hz."""

    def __init__(self, io):
        self.ego_pub = io.create_publisher(Odometry, "idc/ego_state", STATE)
        self.veh_pub = io.create_publisher(PointCloud2, "idc/surrounding_vehicles", STATE)
        self.light_pub = io.create_publisher(JointState, "idc/traffic_lights", STATE)
        self.ego = np.array([1.875, -45.0, 0.0, 0.0, math.pi / 2, 0.0])
        self.send_ego = True
        self.stop = False
        self.io = io
        self.th = threading.Thread(target=self.run, daemon=True)
        self.th.start()

    def run(self):
        while not self.stop:
            stamp = self.io.get_clock().now().to_msg()
            if self.send_ego:
                self.ego_pub.publish(encode_ego_state(self.ego, stamp))
            self.veh_pub.publish(encode_vehicles(VehicleArrays.empty(), stamp))
            self.light_pub.publish(encode_lights({"ns": (2, 10.0), "ew": (0, 10.0), "right": (2, math.inf)}, stamp))
            time.sleep(0.05)


def _collect(io, topic, kind, qos=STATE):
    got = []
    io.create_subscription(kind, topic, lambda m: got.append((time.monotonic(), m)), qos)
    return got


def test_commands_at_10hz_then_stop_on_stale_ego(graph):
    ns, tracker, io = graph
    cmds = _collect(io, "idc/control_cmd", JointTrajectory)
    diags = _collect(io, "/diagnostics", DiagnosticArray, 10)
    feed = Feeder(io)
    try:
        # wait for steady state: the tracker runs on real inputs (not the startup stop); first-time imports
        # and the first candidate decode stall a fresh process for up to about a second
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any(d.status[0].level == DiagnosticStatus.OK for _, d in diags[-3:]):
            time.sleep(0.1)
        assert any(d.status[0].level == DiagnosticStatus.OK for _, d in diags[-3:]), [d.status[0].message for _, d in diags[-5:]]
        time.sleep(2.0)
        t_cut = time.monotonic()
        window = [t for t, _ in cmds if t_cut - 1.5 <= t <= t_cut]
        assert 13 <= len(window) <= 17  # 10 Hz over 1.5 s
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
        while time.monotonic() < deadline and not (tracker.tracker.paths and tracker.tracker.paths[0].id.startswith("right:")):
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
            TrackerNode(context=ctx, namespace=f"/t{uuid.uuid4().hex[:8]}", parameter_overrides=[
                rclpy.parameter.Parameter("models_dir", value=str(tmp_path))])
    finally:
        rclpy.shutdown(context=ctx)
