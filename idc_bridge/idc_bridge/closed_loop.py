"""``python -m idc_bridge.closed_loop``: the whole stack as ROS 2 nodes, one process each, one simulated episode.

planner, tracker, bridge (SUMO + CAN) and vehicle_sim (the car on a simulated CAN bus) run as separate
processes started from the console scripts ``ros2 run`` starts (``idc_planning planner``, ``idc_control
tracker``, ``idc_bridge bridge``, ``idc_bridge vehicle_sim``), talking over DDS on this host, in lock-step
with the bridge's ``/clock`` and faster than real time. Their CAN bus is a :mod:`~idc_bridge.can_hub` process
(python-can's ``socketcand`` client; the ``virtual`` interface does not cross processes). Parameters are the
shipped ``config/*.yaml`` files plus one override file per node; both, and each process's log, are in
``<out>/nodes/``. :func:`sim_nodes` is the layout, shared with ``launch/idc_sim.launch.py``.

This process only observes. ``summary.json``: ``passed``, ``time_to_pass_s``, ``collisions``,
``red_light_violations``; the tracker's own compute from its diagnostics (``tracker_ms_p50/p99`` wall time
per cycle, ``tracker_cpu_ms`` its thread's CPU time); ``latency_ms``: ``input_to_command`` (the bridge's
wall time from each ``/clock`` tick to the command stamped at it) beside ``echo_two_hop`` (a bare rclpy round
trip through two processes, :mod:`idc_bridge.latency_echo_node`, while the loop ran); ``real_time_factor``
(simulated / wall time of the lock-step loop); ``processes`` (pid, entry point and command line of each).
Also the Fig.-6 plot and an animation. With ``record`` (``--record``) the recorder node
(:mod:`idc_bridge.recorder_node`, its own process too) records the drive into ``<out>/recording/``:
``drive.mcap`` and ``can.blf``, which ``python -m idc_bridge.replay`` replays (docs/RECORD_REPLAY.md).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: the stack's nodes in start order (the bridge last: its first step starts the loop)
STACK = ("planner", "tracker", "vehicle_sim", "bridge")
PACKAGE_OF = {"planner": "idc_planning", "tracker": "idc_control", "vehicle_sim": "idc_bridge", "bridge": "idc_bridge"}
PARAMS_FILE_OF = {
    "planner": "planner.yaml",
    "tracker": "tracker.yaml",
    "vehicle_sim": "vehicle_sim.yaml",
    "bridge": "bridge.yaml",
}
#: CAN interface of a simulation (bridge, vehicle_sim and the recorder through a CanHub)
SIM_CAN_INTERFACE = "socketcand"
#: the nodes' numerical libraries on one thread each (the tracker's networks are small: a second thread costs
#: more in wake-ups than it gains, and on a shared host its spinning slows the others); the environment wins
SINGLE_THREADED_MATH = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
START_TIMEOUT_S = 180.0  # wall time for the nodes to come up (model loading, compiled kernels) [s]
STOP_TIMEOUT_S = 10.0  # wall time a node gets to shut down after SIGINT, then it is killed [s]


@dataclass(frozen=True)
class NodeProcess:
    """One node of the layout: which console script of which package, its shipped parameter file and the
    overrides of this run (ROS parameter names, dotted)."""

    name: str
    package: str
    executable: str
    params_file: str
    overrides: dict = field(default_factory=dict)

    def entry_point(self) -> str:
        """``module:function`` of the console script (what ``ros2 run <package> <executable>`` runs).

        Raises:
            LookupError: the package is not installed with that console script.
        """
        from importlib.metadata import entry_points

        for ep in entry_points(group="console_scripts", name=self.executable):
            if ep.dist is None or ep.dist.name.replace("-", "_") == self.package:
                return ep.value
        raise LookupError(
            f"no console script {self.executable!r} of package {self.package} is installed "
            "(pip install -e the package, or source the colcon install)"
        )

    def command(self, namespace: str, params_files: list[Path]) -> list[str]:
        """The command line: this Python running the console script's function with ROS arguments."""
        module, func = self.entry_point().split(":")
        args = [
            sys.executable,
            "-c",
            f"import sys; from {module} import {func}; sys.exit({func}())",
            "--ros-args",
            "-r",
            f"__node:={self.name}",
        ]
        if namespace:
            args += ["-r", f"__ns:={namespace}"]
        for f in params_files:
            args += ["--params-file", str(f)]
        return args


def sim_nodes(
    task: str = "left",
    scenario: str = "scenarios/crossroad.yaml",
    seed: int = 7,
    start_before_stop_m: float = 25.0,
    start_speed_mps: float = 5.0,
    max_steps: int = 600,
    can_interface: str = SIM_CAN_INTERFACE,
    can_channel: str = "vcan_idc",
) -> list[NodeProcess]:
    """The simulation's nodes in start order, with the overrides that make it one: lock-step (``mode:
    simulation``, ``use_sim_time``), the ego's start, the SUMO seed, the simulated car's bus."""
    common = {"scenario_file": scenario, "task": task}
    can = {"can.interface": can_interface, "can.channel": can_channel}
    overrides = {
        "planner": {**common, "use_sim_time": True},
        "tracker": {**common, "use_sim_time": True},
        "vehicle_sim": {
            **common,
            **can,
            "start_before_stop_m": float(start_before_stop_m),
            "start_speed_mps": float(start_speed_mps),
        },
        "bridge": {
            **common,
            **can,
            "mode": "simulation",
            "engage_at_start": True,
            "sumo_seed": int(seed),
            "max_steps": int(max_steps),
        },
    }
    return [NodeProcess(n, PACKAGE_OF[n], n, PARAMS_FILE_OF[n], overrides[n]) for n in STACK]


def recorder_process(
    output_dir: str | Path, name: str, can_interface: str, can_channel: str, metadata: dict[str, str]
) -> NodeProcess:
    """The recorder node (:mod:`idc_bridge.recorder_node`) recording into ``output_dir/name``."""
    return NodeProcess(
        "recorder",
        "idc_bridge",
        "recorder",
        "",
        {
            "output_dir": str(output_dir),
            "name": name,
            "can.interface": can_interface,
            "can.channel": can_channel,
            "metadata_json": json.dumps(metadata),
        },
    )


def nested(flat: dict) -> dict:
    """``{"can.channel": x}`` -> ``{"can": {"channel": x}}`` (a ROS parameter file's layout)."""
    out: dict = {}
    for key, value in flat.items():
        d = out
        *parents, leaf = key.split(".")
        for p in parents:
            d = d.setdefault(p, {})
        d[leaf] = value
    return out


def write_overrides(path: Path, overrides: dict) -> Path:
    """A ROS parameter file (``/**``) with ``overrides``; returns its path."""
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": nested(overrides)}}, sort_keys=False))
    return path


def percentiles(values, qs=(50, 99)) -> dict:
    """``{"p50": .., "p99": .., "n": ..}`` of the finite values (None when there are none)."""
    a = np.asarray([v for v in list(values) if v is not None and np.isfinite(v)], dtype=float)
    out = {f"p{q}": (float(np.percentile(a, q)) if a.size else None) for q in qs}
    out["n"] = int(a.size)
    return out


class LatencyProbe:
    """The latencies of a run: the bare echo's round trips (published by the echo's source, collected here,
    each with its arrival time) and the bridge's own tick-to-command times (in its episode result)."""

    def __init__(self, node) -> None:
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64

        self.round_trips: list[tuple[float, float]] = []  # (arrival [s, steady clock], round trip [ms])
        self.first_tick: float | None = None
        self.window: tuple[float, float] | None = None

        def tick(_msg) -> None:
            if self.first_tick is None:
                self.first_tick = time.perf_counter()

        node.create_subscription(Clock, "/clock", tick, 10)
        node.create_subscription(
            Float64, "latency/round_trip_ms", lambda m: self.round_trips.append((time.perf_counter(), m.data)), 100
        )

    def summary(self, episode: dict | None) -> dict:
        """Latencies [ms]: ``input_to_command`` (the bridge's wall time from each ``/clock`` tick, which starts
        a tracker cycle on its inputs published just before, to the command stamped at that tick),
        ``echo_two_hop`` (the bare rclpy round trip source -> echo -> source while the loop ran) and the ratio
        of their p99s."""
        lo, hi = self.window or (-np.inf, np.inf)
        out = {
            "input_to_command": percentiles((episode or {}).get("command_latency_ms", [])),
            "echo_two_hop": percentiles(rt for t, rt in self.round_trips if lo <= t <= hi),
        }
        a, b = out["input_to_command"]["p99"], out["echo_two_hop"]["p99"]
        out["p99_ratio_to_echo"] = a / b if a is not None and b else None
        return out


class Monitor:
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
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )

        def ns(h) -> int:
            return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

        def row(stamp: int) -> dict:
            return self.rows.setdefault(stamp, {})

        node.create_subscription(
            Odometry, "idc/ego_state", lambda m: row(ns(m.header)).update(ego=decode_ego_state(m).tolist()), qos
        )
        node.create_subscription(
            JointTrajectory,
            "idc/control_cmd",
            lambda m: row(ns(m.header)).update(cmd=decode_command(m)[0].tolist()),
            qos,
        )
        node.create_subscription(
            PointCloud2,
            "idc/surrounding_vehicles",
            lambda m: row(ns(m.header)).update(
                veh=(lambda v: np.stack([v.x, v.y, v.heading], -1) if len(v.x) else np.zeros((0, 3)))(
                    decode_vehicles(m)
                )
            ),
            qos,
        )
        node.create_subscription(
            JointState, "idc/traffic_lights", lambda m: row(ns(m.header)).update(lights=decode_lights(m)), qos
        )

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


class NodeProcesses:
    """The child processes of a run: started, watched (one that exits early is an error naming it, with the
    end of its log) and stopped with SIGINT, as ``ros2 launch`` does."""

    def __init__(self, folder: Path, namespace: str, env: dict) -> None:
        self.folder, self.namespace, self.env = folder, namespace, env
        self.procs: dict[str, subprocess.Popen] = {}
        self.commands: dict[str, list[str]] = {}
        self._logs: dict[str, object] = {}

    def start(self, name: str, command: list[str], pipe_stdout: bool = False) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "w")
        self._logs[name] = log
        self.commands[name] = command
        self.procs[name] = subprocess.Popen(
            command,
            stdout=subprocess.PIPE if pipe_stdout else log,
            stderr=log if pipe_stdout else subprocess.STDOUT,
            env=self.env,
            start_new_session=True,
            text=pipe_stdout,
        )
        return self.procs[name]

    def start_hub(self, timeout_s: float = 30.0) -> int:
        """The CAN hub in a process of its own (no other work shares its interpreter); returns its port."""
        import select

        from .can_hub import SERVING

        proc = self.start("can_hub", [sys.executable, "-m", "idc_bridge.can_hub", "--port", "0"], pipe_stdout=True)
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        line = proc.stdout.readline() if ready else ""
        if not line.startswith(SERVING):
            self.check()
            raise RuntimeError(f"the CAN hub did not start within {timeout_s:.0f} s: {line!r}")
        return int(line[len(SERVING) :].split()[0].rsplit(":", 1)[1])

    def start_node(self, spec: NodeProcess) -> None:
        from idc_planning.resources import resolve_config

        shipped = [resolve_config(spec.params_file)] if spec.params_file else []
        files = [*shipped, write_overrides(self.folder / f"{spec.name}.params.yaml", spec.overrides)]
        self.start(spec.name, spec.command(self.namespace, files))

    def tail(self, name: str, lines: int = 15) -> str:
        try:
            return "\n".join((self.folder / f"{name}.log").read_text().splitlines()[-lines:])
        except OSError:
            return ""

    def check(self) -> None:
        """Raises RuntimeError if a node has exited."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(
                    f"node {name} exited with code {p.returncode} "
                    f"(log {self.folder / (name + '.log')}):\n{self.tail(name)}"
                )

    def wait_until(self, ready, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ready():
            self.check()
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} not ready within {timeout_s:.0f} s (logs in {self.folder})")
            time.sleep(0.05)

    def interrupt(self) -> None:
        """SIGINT to every process still running (the bridge first), as ``ros2 launch`` stops them."""
        for name in reversed(list(self.procs)):
            if self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGINT)
        self._deadline = time.monotonic() + STOP_TIMEOUT_S

    def wait(self) -> dict[str, int | None]:
        """Wait for the interrupted processes (:data:`STOP_TIMEOUT_S` in all); one that does not end is killed."""
        deadline = getattr(self, "_deadline", time.monotonic() + STOP_TIMEOUT_S)
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for log in self._logs.values():
            log.close()
        return {n: p.returncode for n, p in self.procs.items()}

    def stop(self) -> dict[str, int | None]:
        """:meth:`interrupt`, then :meth:`wait`."""
        self.interrupt()
        return self.wait()

    def layout(self, entry_points: dict[str, str]) -> dict:
        return {
            n: {
                "pid": p.pid,
                "entry_point": entry_points.get(n, ""),
                "command": self.commands[n],
                "returncode": p.returncode,
            }
            for n, p in self.procs.items()
        }


def run(
    task: str = "left",
    out: str = "demo_out",
    scenario: str = "scenarios/crossroad.yaml",
    seed: int = 7,
    start_before_stop_m: float = 25.0,
    start_speed_mps: float = 5.0,
    animation: bool = True,
    timeout_s: float = 600.0,
    max_steps: int = 600,
    record: bool = False,
) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from idc_control.situation import TaskContext
    from idc_planning.planner import pregenerated_paths
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    from .can_hub import LOOPBACK, hub_clients
    from .recorder import recording_summary
    from .report import animate_episode, plot_episode

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(resolve_config(scenario))  # a bad scenario or task fails here, before anything starts
    tctx = TaskContext(sc, task)
    channel = f"vcan_{uuid.uuid4().hex[:8]}"
    ns = f"/sim{os.getpid()}"
    specs = sim_nodes(task, scenario, seed, start_before_stop_m, start_speed_mps, max_steps, SIM_CAN_INTERFACE, channel)
    procs = NodeProcesses(out_dir / "nodes", ns, {**SINGLE_THREADED_MATH, **os.environ, "PYTHONUNBUFFERED": "1"})
    procs.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    procs.folder.mkdir(parents=True, exist_ok=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    nodes, executors = [], []
    finished, wall, loop_wall, recording = False, float("nan"), float("nan"), None
    try:
        port = procs.start_hub()
        procs.env["CAN_CONFIG"] = json.dumps({"host": LOOPBACK, "port": port, "tcp_tune": True})

        def spin(node) -> None:  # one executor per node, each on its own thread
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            executors.append(ex)
            threading.Thread(target=ex.spin, daemon=True).start()
            nodes.append(node)

        probe_node = rclpy.create_node("latency_probe", context=ctx, namespace=ns)
        probe = LatencyProbe(probe_node)
        spin(probe_node)
        monitor_node = rclpy.create_node("monitor", context=ctx, namespace=ns)
        monitor = Monitor(monitor_node, task)
        spin(monitor_node)
        if record:
            procs.start_node(
                recorder_process(
                    out_dir,
                    "recording",
                    SIM_CAN_INTERFACE,
                    channel,
                    {
                        "scenario_file": scenario,
                        "task": task,
                        "mode": "simulation",
                        "seed": str(seed),
                        "step_length_s": "0.1",
                        "tracker_params": json.dumps([str(resolve_config("tracker.yaml"))]),
                        "bridge_params": str(resolve_config("bridge.yaml")),
                    },
                )
            )
        for spec in specs[:-1]:
            procs.start_node(spec)
        python = [sys.executable, "-m", "idc_bridge.latency_echo_node", "--ros-args", "-r", f"__ns:={ns}"]
        procs.start("latency_echo", python + ["-p", "role:=echo"])
        procs.start("latency_source", python + ["-r", "__node:=latency_source", "-p", "role:=source"])
        count = monitor_node.count_publishers
        can_clients = 1 + record

        def recorder_ready() -> bool:
            subs = monitor_node.get_subscriptions_info_by_topic(f"{ns}/idc/control_cmd")
            return not record or any(i.node_name == "recorder" for i in subs)

        procs.wait_until(
            lambda: (
                count(f"{ns}/idc/control_cmd") >= 1
                and count(f"{ns}/idc/candidate_paths") >= 1
                and count(f"{ns}/latency/pong") >= 1
                and count(f"{ns}/latency/round_trip_ms") >= 1
                and recorder_ready()
                and hub_clients(LOOPBACK, port, channel) >= can_clients
            ),
            START_TIMEOUT_S,
            "planner, tracker, vehicle_sim, the latency echo and the recorder",
        )
        time.sleep(0.5)  # the latched candidate paths reach the tracker
        procs.start_node(specs[-1])
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        while not monitor.done.wait(timeout=0.2):
            procs.check()
            if time.monotonic() > deadline:
                break
        finished = monitor.done.is_set()
        wall = time.monotonic() - t0
        first_tick = probe.first_tick if probe.first_tick is not None else time.perf_counter()
        probe.window = (first_tick, time.perf_counter())
        loop_wall = probe.window[1] - probe.window[0]  # the lock-step loop, from the first /clock
        time.sleep(0.3)  # the last messages reach the monitor and the recorder
    finally:
        procs.interrupt()  # they shut down while this process writes its results
        for ex in executors:
            ex.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if not finished:  # an error or a timeout: nothing to write, the processes end now
            procs.wait()
    try:
        if not finished:
            raise RuntimeError(f"the episode did not finish within {timeout_s} s wall time (logs in {procs.folder})")
        paths = pregenerated_paths(sc, task)
        log = monitor.log(tctx.signal_group, [p.id for p in paths])
        log.save(out_dir / "episode.json")
        if log.t:
            plot_episode(log, out_dir / "episode.png")
        if animation and log.t:
            animate_episode(log, sc, paths, out_dir / "episode.gif")
    finally:
        returncodes = procs.wait()
    if record:
        recording = recording_summary(out_dir / "recording")
    s = log.summary()
    ms = np.asarray([m for m in log.compute_ms if np.isfinite(m)]) if log.compute_ms else np.zeros(1)
    entry = {spec.name: spec.entry_point() for spec in specs}
    if record:
        entry["recorder"] = recorder_process("", "", "", "", {}).entry_point()
    s.update(
        {
            "tracker_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
            "tracker_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
            "latency_ms": probe.summary(monitor.episode),
            "tracker_cpu_ms": percentiles(
                float(r["diag"]["cpu_ms"]) for r in monitor.rows.values() if "cpu_ms" in r.get("diag", {})
            ),
            "wall_time_s": wall,
            "loop_wall_s": loop_wall,
            "real_time_factor": (log.steps * 0.1) / loop_wall if loop_wall > 0 else None,
            "bridge": {k: v for k, v in (monitor.episode or {}).items() if k != "command_latency_ms"},
            "seed": seed,
            "scenario": sc.name,
            "through": "ROS 2 nodes",
            "processes": procs.layout(entry),
            "closed_loop_pid": os.getpid(),
            "namespace": ns,
            "exit_codes": returncodes,
            "recording": recording,
        }
    )
    (out_dir / "summary.json").write_text(json.dumps(s, indent=2))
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
    ap.add_argument(
        "--record",
        action="store_true",
        help="record the drive into OUT/recording/ (drive.mcap, can.blf) for python -m idc_bridge.replay",
    )
    args = ap.parse_args(argv)
    try:
        s = run(
            args.task,
            args.out,
            args.scenario,
            args.seed,
            args.start_before_stop,
            args.start_speed,
            not args.no_animation,
            max_steps=args.max_steps,
            record=args.record,
        )
    except (KeyError, FileNotFoundError, LookupError, RuntimeError) as exc:
        print(f"closed_loop: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        return 1
    print(json.dumps(s, indent=2))
    lat, cpu = s["latency_ms"], s["tracker_cpu_ms"]

    def ms(d: dict) -> str:
        return "/".join("n/a" if d[k] is None else f"{d[k]:.2f}" for k in ("p50", "p99"))

    print(
        f"tracker compute p50/p99 {s['tracker_ms_p50']:.2f}/{s['tracker_ms_p99']:.2f} ms (thread CPU {ms(cpu)} ms); "
        f"tick-to-command {ms(lat['input_to_command'])} ms; bare rclpy echo {ms(lat['echo_two_hop'])} ms"
    )
    print(
        f"wrote {Path(args.out) / 'summary.json'}, episode.png"
        + ("" if args.no_animation else ", episode.gif")
        + (f", {Path(args.out) / 'recording'}/" if args.record else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
