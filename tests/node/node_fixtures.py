"""Fixtures shared by the node tests (imported by name into a test module: ``from node_fixtures import models``)."""

from __future__ import annotations

import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy

STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained but contract-complete checkpoints for every task (the node logic does not need skill)."""
    import torch

    from idc_control.checkpoint import contract, save_checkpoint
    from idc_control.networks import Actor, Critic
    from idc_control.situation import TaskContext
    from idc_control.vehicle import ActionScaling, VehicleParams
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    sc = load_scenario(resolve_config("crossroad"))
    out = tmp_path_factory.mktemp("models")
    for i, task in enumerate(sc.task_names):
        ctx = TaskContext(sc, task)
        torch.manual_seed(i)
        meta = contract(ctx, (64, 64), ActionScaling.from_vehicle(VehicleParams()))
        save_checkpoint(out / f"{task}.pt", Actor(ctx.layout.dim, (64, 64)), Critic(ctx.layout.dim, (64, 64)), meta)
    return out


class Feeder:
    """Publishes ego state (a car at standstill on the left-turn lane), vehicles and lights at 20 Hz from the
    node ``io``. ``stamp[name]`` (ego, vehicles, lights), when set, gives the header stamp of that input
    instead of ``io``'s clock; ``send_ego = False`` stops the ego state; ``vehicles`` (None: none) is sent."""

    def __init__(self, io) -> None:
        import math
        import threading

        import numpy as np
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import JointState, PointCloud2

        self.ego_pub = io.create_publisher(Odometry, "idc/ego_state", STATE)
        self.veh_pub = io.create_publisher(PointCloud2, "idc/surrounding_vehicles", STATE)
        self.light_pub = io.create_publisher(JointState, "idc/traffic_lights", STATE)
        self.ego = np.array([1.875, -45.0, 0.0, 0.0, math.pi / 2, 0.0])
        self.send_ego = True
        self.vehicles = None
        self.stamp: dict = {}
        self.stop = False
        self.io = io
        self.th = threading.Thread(target=self.run, daemon=True)
        self.th.start()

    def run(self) -> None:
        import math
        import time

        from idc_control.msgs import encode_ego_state, encode_lights, encode_vehicles
        from idc_control.situation import VehicleArrays

        while not self.stop:
            now = self.io.get_clock().now().to_msg()
            stamps = {k: (self.stamp[k]() if self.stamp.get(k) else now) for k in ("ego", "vehicles", "lights")}
            if self.send_ego:
                self.ego_pub.publish(encode_ego_state(self.ego, stamps["ego"]))
            vehicles = VehicleArrays.empty() if self.vehicles is None else self.vehicles
            self.veh_pub.publish(encode_vehicles(vehicles, stamps["vehicles"]))
            self.light_pub.publish(
                encode_lights({"ns": (2, 10.0), "ew": (0, 10.0), "right": (2, math.inf)}, stamps["lights"])
            )
            time.sleep(0.05)


def collect(io, topic: str, kind, qos=None) -> list:
    """Subscribe ``io`` to ``topic``; returns the list that fills with ``(time.monotonic(), message)``."""
    import time

    got: list = []
    io.create_subscription(kind, topic, lambda m: got.append((time.monotonic(), m)), STATE if qos is None else qos)
    return got


def spin_each(ctx, nodes) -> tuple[list, list]:
    """One SingleThreadedExecutor per node, each in a thread of its own, as separate processes would have
    (rclpy's MultiThreadedExecutor over all nodes delivers in bursts with pauses of up to a second: seen).
    Returns (executors, threads) for :func:`stop_spinning`."""
    import threading

    from rclpy.executors import SingleThreadedExecutor

    executors, threads = [], []
    for n in nodes:
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(n)
        executors.append(ex)
        threads.append(threading.Thread(target=ex.spin, daemon=True))
        threads[-1].start()
    return executors, threads


def stop_spinning(ctx, nodes, executors, threads) -> None:
    import rclpy

    for ex in executors:
        ex.shutdown()
    for n in nodes:
        n.destroy_node()
    rclpy.shutdown(context=ctx)
    for th in threads:
        th.join(timeout=5)
