"""``python -m idc_bridge.closed_loop``: the whole stack as ROS 2 nodes, one simulated episode.

planner, tracker, bridge (SUMO + CAN) and vehicle_sim (the car on a virtual CAN bus) run as real nodes
in one process (python-can's ``virtual`` bus connects buses of one process), talking over DDS on this
host, in lock-step with ``/clock`` and faster than real time. Parameters come from the same
``config/*.yaml`` files the car uses, with the simulation's overrides (virtual CAN, ``use_sim_time``).
A recorder node listens to the topics and writes ``summary.json`` (``passed``, ``time_to_pass_s``,
``collisions``, ``red_light_violations``, ``tracker_ms_p99``), the Fig.-6 plot and an animation.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _params(file: str, node: str, overrides: dict):
    import rclpy

    from idc_planning.resources import resolve_config
    from idc_planning.settings import load_yaml, node_parameters

    path = resolve_config(file)
    flat = _flatten(node_parameters(load_yaml(path) or {}, node, source=str(path)))
    flat.update(overrides)
    return [rclpy.parameter.Parameter(k, value=v) for k, v in flat.items()]


class Recorder:
    """Collects what a person would watch: commands, ego state, tracker diagnostics, vehicles, lights."""

    def __init__(self, node, task: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from idc_control.msgs import decode_command, decode_ego_state, decode_lights, decode_vehicles

        self.task = task
        self.rows: dict[int, dict] = {}
        self.episode: dict | None = None
        self.done = threading.Event()
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

        def ns(h) -> int:
            return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

        def row(stamp: int) -> dict:
            return self.rows.setdefault(stamp, {})

        node.create_subscription(Odometry, "idc/ego_state",
                                 lambda m: row(ns(m.header)).update(ego=decode_ego_state(m).tolist()), qos)
        node.create_subscription(JointTrajectory, "idc/control_cmd",
                                 lambda m: row(ns(m.header)).update(cmd=decode_command(m)[0].tolist()), qos)
        node.create_subscription(PointCloud2, "idc/surrounding_vehicles", lambda m: row(ns(m.header)).update(
            veh=(lambda v: np.stack([v.x, v.y, v.heading], -1) if len(v.x) else np.zeros((0, 3)))(decode_vehicles(m))),
            qos)
        node.create_subscription(JointState, "idc/traffic_lights",
                                 lambda m: row(ns(m.header)).update(lights=decode_lights(m)), qos)

        def on_diag(m):
            for st in m.status:
                if st.name.endswith(": tracker"):
                    kv = {x.key: x.value for x in st.values}
                    row(ns(m.header)).update(diag=kv)

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos)

        def on_episode(m):
            self.episode = json.loads(m.data)
            self.done.set()

        node.create_subscription(String, "idc/episode", on_episode, latched)

    def log(self, signal_group: str, candidate_ids: list[str]):
        from .episode_log import EpisodeLog

        log = EpisodeLog(self.task, self.episode.get("outcome", "error"), int(self.episode.get("steps", 0)))
        for stamp in sorted(self.rows):
            r = self.rows[stamp]
            if "ego" not in r or "cmd" not in r:
                continue
            d = r.get("diag", {})
            log.t.append(stamp * 1e-9)
            log.ego.append(r["ego"])
            log.command.append(r["cmd"])
            raw = d.get("raw_action", "nan rad, nan m/s^2").replace(" rad", "").replace(" m/s^2", "").split(",")
            log.raw_action.append([float(x) for x in raw])
            sel = d.get("selected", "")
            log.chosen.append(candidate_ids.index(sel) if sel in candidate_ids else -1)
            log.values.append([float(x) for x in d.get("values", "").split()] or [float("nan")])
            log.shield.append(d.get("shield", "stop"))
            log.compute_ms.append(float(d.get("compute_ms", "nan")))
            log.light.append(r.get("lights", {}).get(signal_group, "red"))
            log.vehicles.append(r.get("veh", np.zeros((0, 3))))
        n = max(len(v) for v in log.values) if log.values else 1
        log.values = [v + [float("nan")] * (n - len(v)) for v in log.values]
        return log


def run(task: str = "left", out: str = "demo_out", scenario: str = "scenarios/crossroad.yaml", seed: int = 7,
        start_before_stop_m: float = 25.0, start_speed_mps: float = 5.0, animation: bool = True,
        timeout_s: float = 600.0, max_steps: int = 600) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from idc_control.situation import TaskContext
    from idc_control.tracker_node import TrackerNode
    from idc_planning.planner import pregenerated_paths
    from idc_planning.planner_node import PlannerNode
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    from .bridge_node import BridgeNode
    from .report import animate_episode, plot_episode
    from .vehicle_sim_node import VehicleSimNode

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    channel = f"idc_{uuid.uuid4().hex[:8]}"
    common = {"scenario_file": scenario, "task": task}
    sim_time = {"use_sim_time": True}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f"/sim{os.getpid()}"
    nodes = []
    try:
        recorder_node = rclpy.create_node("recorder", context=ctx, namespace=ns)
        recorder = Recorder(recorder_node, task)
        nodes.append(recorder_node)
        nodes.append(PlannerNode(context=ctx, namespace=ns,
                                 parameter_overrides=_params("planner.yaml", "planner", {**common, **sim_time})))
        nodes.append(TrackerNode(context=ctx, namespace=ns,
                                 parameter_overrides=_params("tracker.yaml", "tracker", {**common, **sim_time})))
        can = {"can.interface": "virtual", "can.channel": channel}
        nodes.append(VehicleSimNode(context=ctx, namespace=ns, parameter_overrides=_params(
            "vehicle_sim.yaml", "vehicle_sim", {**common, **can, "start_before_stop_m": start_before_stop_m,
                                           "start_speed_mps": start_speed_mps})))
        # One single-threaded executor per node, each in its own thread: rclpy's MultiThreadedExecutor over
        # all nodes was the loop's bottleneck (its scheduling, not DDS).
        executors = []

        def spin(node) -> None:
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            executors.append(ex)
            threading.Thread(target=ex.spin, daemon=True).start()

        for n in nodes:
            spin(n)
        time.sleep(1.0)  # discovery and the latched candidate paths before the loop starts
        bridge = BridgeNode(context=ctx, namespace=ns, parameter_overrides=_params(
            "bridge.yaml", "bridge", {**common, **can, "mode": "simulation", "engage_at_start": True,
                                      "sumo_seed": seed,
                                      "max_steps": max_steps}))
        nodes.append(bridge)
        spin(bridge)
        t0 = time.monotonic()
        finished = recorder.done.wait(timeout=timeout_s)
        wall = time.monotonic() - t0
        time.sleep(0.3)
        for ex in executors:
            ex.shutdown()
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if not finished:
        raise RuntimeError(f"the episode did not finish within {timeout_s} s wall time")
    sc = load_scenario(resolve_config(scenario))
    tctx = TaskContext(sc, task)
    paths = pregenerated_paths(sc, task)
    log = recorder.log(tctx.signal_group, [p.id for p in paths])
    s = log.summary()
    ms = np.asarray([m for m in log.compute_ms if np.isfinite(m)]) if log.compute_ms else np.zeros(1)
    s.update({"tracker_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
              "tracker_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
              "wall_time_s": wall, "real_time_factor": (log.steps * 0.1) / wall if wall > 0 else None,
              "bridge": recorder.episode, "seed": seed, "scenario": sc.name, "through": "ROS 2 nodes"})
    (out_dir / "summary.json").write_text(json.dumps(s, indent=2))
    log.save(out_dir / "episode.json")
    if log.t:
        plot_episode(log, out_dir / "episode.png")
    if animation and log.t:
        animate_episode(log, sc, paths, out_dir / "episode.gif")
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m idc_bridge.closed_loop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="left")
    ap.add_argument("--scenario", default="scenarios/crossroad.yaml")
    ap.add_argument("--seed", type=int, default=7, help="SUMO seed (default: %(default)s)")
    ap.add_argument("--start-before-stop", type=float, default=25.0, help="ego start before the stop line [m]")
    ap.add_argument("--start-speed", type=float, default=5.0, help="ego start speed [m/s]")
    ap.add_argument("--max-steps", type=int, default=600, help="episode limit [steps of 0.1 s]")
    ap.add_argument("--out", default="demo_out")
    ap.add_argument("--no-animation", action="store_true")
    args = ap.parse_args(argv)
    s = run(args.task, args.out, args.scenario, args.seed, args.start_before_stop, args.start_speed,
            not args.no_animation, max_steps=args.max_steps)
    print(json.dumps(s, indent=2))
    print(f"wrote {Path(args.out) / 'summary.json'}, episode.png" + ("" if args.no_animation else ", episode.gif"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
