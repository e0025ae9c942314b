"""``python -m idc_control.bench``: how fast the tracker decides, against an Ipopt MPC, and through ROS.

1. Realistic states: the tracker drives the ego through SUMO traffic (libsumo, the scenario's flows and
   signal plan) and every cycle's inputs (ego, vehicles, lights) are recorded (``--states-file``: kept in,
   or read back from, an ``.npz`` file of numpy arrays and a JSON header, loaded with ``allow_pickle=False``,
   so that two versions of the tracker are timed on the same states; the closed loop diverges at the first
   command that differs in the last digit).
2. Tracker compute per cycle on those states (observations of every candidate, critic, actor, shield),
   one core (BLAS limited to one thread), over ``--cycles`` cycles (the states repeated in order),
   p50/p95/p99/p99.9/p99.99/max of the wall time and of the thread's CPU time (on a shared host the wall
   time's tail is the scheduler's, the CPU time's is the tracker's) and the worst cycle; first under Python's
   automatic garbage collection, then under :class:`~idc_control.realtime.GcPolicy`, each counting the
   collections that start inside a cycle (``--gc-load``: a node's message traffic between cycles); then the
   same states with the shield's other QP solver (``osqp_*`` or ``daqp_*`` keys).
3. The same decisions by the MPC solving the paper's OCP per candidate with Ipopt, on M of the states.
4. Through ROS on this host: the tracker node's command latency (tick start -> command received by
   another node, plus the ego-state transport publish -> receive) and the 10 Hz timer's period jitter;
   then the floor of any rclpy tracker: the round trip of the same ego message through a bare echo node
   in its own process (two hops, nothing computed), ``ros_echo_round_trip_ms_*``.

The SUMO part imports ``idc_bridge`` at run time: a tool, not a library dependency of idc_control.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import zipfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path as FsPath  # noqa: E402
from typing import Any, Literal  # noqa: E402

import numpy as np  # noqa: E402

from idc_planning.planner import pregenerated_paths  # noqa: E402
from idc_planning.resources import DEFAULT_SCENARIO, resolve_config  # noqa: E402
from idc_planning.scenario import load_scenario  # noqa: E402

from .checkpoint import shipped_model  # noqa: E402
from .constraints import ConstraintSettings, collided  # noqa: E402
from .realtime import GcPolicy, GcSettings  # noqa: E402
from .tracker import Tracker, load_tracker  # noqa: E402
from .vehicle import ego_step  # noqa: E402


def _pct(a, qs=(50, 95, 99)) -> list[float]:
    a = np.asarray(a) * 1e3
    return [float(np.percentile(a, q)) for q in qs]


def record_states(tracker: Tracker, n: int, seed: int = 0, progress: bool = True) -> list[tuple]:
    """(ego, vehicles, lights) of ``n`` cycles with the tracker driving the ego in SUMO."""
    from tqdm import tqdm

    from idc_bridge.sumo_sim import SumoSim

    sc, ctx = tracker.ctx.scenario, tracker.ctx
    rng = np.random.default_rng(seed)
    entry = ctx.entry_lane
    states = []
    cons = ConstraintSettings()
    with SumoSim(sc, seed=seed) as sim:
        sim.warm_up(60.0)

        def start():
            d = rng.uniform(5.0, 35.0)
            xy = entry.end - entry.direction * d
            ego = np.array([xy[0], xy[1], rng.uniform(0, 8), 0.0, entry.heading, 0.0])
            v = sim.vehicles()
            if len(v):
                hit = np.hypot(v.x - ego[0], v.y - ego[1]) < 6.0
                sim.remove_vehicles([v.ids[i] for i in np.flatnonzero(hit)])
            sim.add_ego(ego[0], ego[1], ego[4], ego[2], ctx.route.code)
            tracker.set_candidates(tracker.paths)
            return ego

        ego = start()
        steps = 0
        for _ in tqdm(range(n), desc="recording states", disable=not progress):
            v = sim.vehicles()
            lights = sim.light_states()
            states.append((ego.copy(), v, lights))
            d = tracker.step(ego, v, lights)
            ego = ego_step(ego, d.command, ctx.vehicle)
            sim.move_ego(ego[0], ego[1], ego[4], ego[2])
            sim.step()
            steps += 1
            others = np.stack([v.x, v.y, v.speed, v.heading], -1) if len(v) else np.zeros((0, 4))
            exit_lane = sc.lanes[ctx.spec.exit_lanes[0]]
            passed = float(np.dot(ego[:2], exit_lane.direction)) - sc.arms[exit_lane.arm].stop_line_m > 10
            if passed or steps > 400 or (len(others) and collided(ego, others, cons)):
                sim.remove_ego()
                ego = start()
                steps = 0
    return states


STATES_FORMAT = "idc_control.bench.states"
STATES_VERSION = 1
LIGHT_CODES = ("red", "yellow", "green")
_VEHICLE_FLOATS = ("x", "y", "heading", "speed", "length", "width")


class StatesFileError(ValueError):
    """A states file that is not one :func:`save_states` wrote (the message names the file)."""


def save_states(path: str | FsPath, states: list[tuple], meta: dict | None = None) -> None:
    """Write recorded (ego, vehicles, lights) cycles to ``path`` as ``.npz`` (numpy arrays only, no pickle):
    the egos (N, 6), the vehicles of all cycles end to end with each cycle's offset (N + 1,), the lights as
    codes (N, G) of ``LIGHT_CODES`` (-1: absent) and a JSON ``meta`` (format, version, light groups, ``meta``)."""
    n = len(states)
    groups = sorted({g for _, _, lights in states for g in lights})
    counts = np.array([len(v) for _, v, _ in states], dtype=np.int64)
    offset = np.concatenate([[0], np.cumsum(counts)])
    arrays: dict[str, np.ndarray] = {
        "ego": np.array([np.asarray(e, float) for e, _, _ in states]).reshape(n, 6),
        "vehicle_offset": offset,
    }
    for f in _VEHICLE_FLOATS:
        parts = [
            np.full(len(v), np.nan) if getattr(v, f) is None else np.asarray(getattr(v, f), float) for _, v, _ in states
        ]
        arrays[f"vehicle_{f}"] = np.concatenate(parts) if parts else np.zeros(0)
    routes = [np.asarray(v.route, np.int64) for _, v, _ in states]
    arrays["vehicle_route"] = np.concatenate(routes) if routes else np.zeros(0, np.int64)
    lights = np.full((n, len(groups)), -1, dtype=np.int8)
    for i, (_, _, li) in enumerate(states):
        for j, g in enumerate(groups):
            if g in li:
                lights[i, j] = LIGHT_CODES.index(li[g])
    arrays["lights"] = lights
    info = {"format": STATES_FORMAT, "version": STATES_VERSION, "light_groups": groups, **(meta or {})}
    arrays["meta"] = np.array(json.dumps(info))
    path = FsPath(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:  # a file object: np.savez would append ".npz" to a name without it
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]  # mypy: a key might be allow_pickle; none is


def load_states(path: str | FsPath) -> tuple[list[tuple], dict]:
    """The (ego, vehicles, lights) cycles and the metadata :func:`save_states` wrote to ``path``; anything else
    (not an npz, a pickle, another npz, inconsistent arrays) raises :class:`StatesFileError` naming the file.
    Never unpickles (``allow_pickle=False``)."""
    from .situation import VehicleArrays

    keys = ("ego", "vehicle_offset", "vehicle_route", "lights", "meta", *(f"vehicle_{f}" for f in _VEHICLE_FLOATS))
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise StatesFileError(f"{path}: a single .npy array, not a recorded-states .npz file")
        with z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise StatesFileError(f"{path}: not a recorded-states file (no {', '.join(missing)})")
            a = {k: z[k] for k in keys}
        meta = json.loads(str(a["meta"]))
    except StatesFileError:
        raise
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile) as e:
        raise StatesFileError(f"{path}: not a recorded-states .npz file ({type(e).__name__}: {e})") from None
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt != STATES_FORMAT:
        raise StatesFileError(f"{path}: not a recorded-states file (format {fmt!r}, expected {STATES_FORMAT!r})")
    if meta.get("version") != STATES_VERSION:
        raise StatesFileError(f"{path}: states file version {meta.get('version')}, this bench reads {STATES_VERSION}")
    ego, off, lights = a["ego"], a["vehicle_offset"], a["lights"]
    groups = meta.get("light_groups")
    n = len(ego)
    total = len(a["vehicle_x"])
    problem = None
    if ego.ndim != 2 or ego.shape[1] != 6 or ego.dtype != np.float64:
        problem = f"ego array {ego.shape} {ego.dtype}, expected (N, 6) float64"
    elif off.shape != (n + 1,) or off.dtype.kind != "i" or off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 0):
        problem = f"vehicle_offset {off.shape} inconsistent with {n} cycles and {total} vehicles"
    elif (
        any(a[f"vehicle_{f}"].shape != (total,) or a[f"vehicle_{f}"].dtype != np.float64 for f in _VEHICLE_FLOATS)
        or a["vehicle_route"].shape != (total,)
        or a["vehicle_route"].dtype.kind != "i"
    ):
        problem = "vehicle arrays of different lengths or types"
    elif (
        not isinstance(groups, list)
        or lights.shape != (n, len(groups))
        or lights.dtype != np.int8
        or np.any((lights < -1) | (lights >= len(LIGHT_CODES)))
    ):
        problem = f"lights {lights.shape} {lights.dtype} inconsistent with groups {groups!r}"
    if problem:
        raise StatesFileError(f"{path}: {problem}")
    states = []
    for i in range(n):
        sl = slice(int(off[i]), int(off[i + 1]))
        x, y, h, v, ln, w = (a[f"vehicle_{f}"][sl] for f in _VEHICLE_FLOATS)
        veh = VehicleArrays(
            x,
            y,
            h,
            v,
            a["vehicle_route"][sl],
            None if np.isnan(ln).all() and len(ln) else ln,
            None if np.isnan(w).all() and len(w) else w,
            [],
        )
        li = {g: LIGHT_CODES[c] for g, c in zip(groups, lights[i].tolist()) if c >= 0}
        states.append((ego[i].copy(), veh, li))
    return states, meta


def recorded_states(tracker: Tracker, n: int, path: str | None) -> list[tuple]:
    """:func:`record_states` of ``n`` cycles, or the states kept in ``path`` (an ``.npz`` of
    :func:`save_states`; written when it does not exist yet)."""
    if path and FsPath(path).exists():
        states, _ = load_states(path)
        if len(states) < n:
            raise StatesFileError(f"{path}: {len(states)} states recorded, {n} asked for")
        return states[:n]
    states = record_states(tracker, n)
    if path:
        save_states(path, states, {"scenario": tracker.ctx.scenario.name, "task": tracker.ctx.task, "seed": 0})
    return states


#: percentiles of the per-cycle times reported (``p99_99``: the 99.99th)
QUANTILES = (50, 95, 99, 99.9, 99.99)


def _quantile_stats(prefix: str, seconds: np.ndarray) -> dict[str, float]:
    """``{prefix}_p50 ... {prefix}_p99_99`` and ``{prefix}_max`` of ``seconds`` [ms]."""
    ms = np.asarray(seconds) * 1e3
    out = {f"{prefix}_p{q:g}".replace(".", "_"): float(v) for q, v in zip(QUANTILES, np.percentile(ms, QUANTILES))}
    out[f"{prefix}_max"] = float(ms.max())
    return out


#: cycles a :class:`MessageLoad` keeps its objects alive (a node's queues, history and caches)
LOAD_KEEP_CYCLES = 100


class MessageLoad:
    """What a ROS node allocates between two control cycles, for the collector: ``objects`` small container
    objects per cycle (decoded messages, callback arguments), each kept alive for ``LOAD_KEEP_CYCLES`` cycles,
    so that they survive into the older generations as a node's traffic does. Without it the bench's loop
    allocates almost nothing that outlives a cycle, and Python's automatic collection seldom runs at all."""

    def __init__(self, objects: int) -> None:
        from collections import deque

        self.objects = int(objects)
        self._ring: deque = deque(maxlen=LOAD_KEEP_CYCLES)

    def __call__(self) -> None:
        if self.objects:
            self._ring.append([{"seq": j, "data": [j]} for j in range(self.objects // 2)])


def time_tracker(
    tracker: Tracker,
    states: list[tuple],
    cycles: int | None = None,
    gc_policy: GcPolicy | None = None,
    load_objects: int = 0,
) -> dict:
    """Per-cycle wall and thread CPU time [ms] of :meth:`Tracker.step` over ``cycles`` cycles (default: one per
    state; more repeat the states in order), the shield's decision counts, the wall time by shield outcome
    (``tracker_ms_by_shield``: which cycles make the tail), the worst cycle, and the garbage collections that
    started inside a cycle (counted with ``gc.callbacks``). ``gc_policy``: its :meth:`~GcPolicy.between_cycles`
    runs after every cycle (default: a monitor only, Python's automatic collection); then ``load_objects``
    objects are allocated (:class:`MessageLoad`) before the next cycle."""
    n = int(cycles or len(states))
    if n < 1 or not states:
        raise ValueError(f"time_tracker: {len(states)} states, {n} cycles: need at least one of each")
    policy = gc_policy or GcPolicy(GcSettings(enabled=False))
    policy.install_monitor()
    load = MessageLoad(load_objects)
    gc0, pause0 = policy.collections_in_cycle, policy.pause_in_cycle_s
    stats0 = [st["collections"] for st in gc.get_stats()]
    tracker.set_candidates(tracker.paths)
    times, cpu, between, between_cpu = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    gc_hit = np.zeros(n, dtype=bool)
    status = []
    for i in range(n):
        ego, v, lights = states[i % len(states)]
        before = policy.collections_in_cycle
        with policy.cycle():
            c, t = time.thread_time(), time.perf_counter()
            d = tracker.step(ego, v, lights)
            times[i] = time.perf_counter() - t
            cpu[i] = time.thread_time() - c
        gc_hit[i] = policy.collections_in_cycle > before
        status.append(d.shield_status)
        c, t = time.thread_time(), time.perf_counter()
        policy.between_cycles()
        between[i] = time.perf_counter() - t
        between_cpu[i] = time.thread_time() - c
        load()
    p50, p95, p99 = _pct(times)
    c50, c95, c99 = _pct(cpu)
    status_a = np.array(status)
    names, counts = np.unique(status_a, return_counts=True)
    by_status = {str(k): dict(zip(("p50", "p99"), _pct(times[status_a == k], (50, 99)))) for k in names}
    worst, worst_cpu = int(np.argmax(times)), int(np.argmax(cpu))
    out: dict[str, Any] = {
        "tracker_ms_p50": p50,
        "tracker_ms_p95": p95,
        "tracker_ms_p99": p99,
        "tracker_ms_max": float(np.max(times) * 1e3),
        "tracker_cpu_ms_p50": c50,
        "tracker_cpu_ms_p95": c95,
        "tracker_cpu_ms_p99": c99,
        "tracker_cpu_ms_max": float(np.max(cpu) * 1e3),
    }
    out.update(_quantile_stats("tracker_ms", times))
    out.update(_quantile_stats("tracker_cpu_ms", cpu))

    def cycle_record(k: int) -> dict:
        return {
            "cycle": k,
            "state": k % len(states),
            "wall_ms": float(times[k] * 1e3),
            "cpu_ms": float(cpu[k] * 1e3),
            "shield": status[k],
            "gc_inside": bool(gc_hit[k]),
        }

    out.update(
        {
            "shield_status_counts": {str(k): int(c) for k, c in zip(names, counts)},
            "tracker_ms_by_shield": by_status,
            "states": len(states),
            "cycles": n,
            "worst_cycle": cycle_record(worst),
            "worst_cpu_cycle": cycle_record(worst_cpu),
            "gc_policy": "between cycles" if policy.settings.enabled else "automatic",
            "gc_collections_inside_cycles": policy.collections_in_cycle - gc0,
            "gc_collections_by_generation": [st["collections"] - c for st, c in zip(gc.get_stats(), stats0)],
            "load_objects_per_cycle": load.objects,
            "gc_pause_inside_cycles_ms": 1e3 * (policy.pause_in_cycle_s - pause0),
            "tracker_ms_max_without_gc_inside": float(times[~gc_hit].max() * 1e3) if (~gc_hit).any() else 0.0,
            "between_cycles_ms_p99": _pct(between, (99,))[0],
            "between_cycles_ms_max": float(between.max() * 1e3),
            "between_cycles_cpu_ms_max": float(between_cpu.max() * 1e3),
        }
    )
    return out


def time_gc_policies(
    tracker: Tracker,
    states: list[tuple],
    cycles: int,
    policies: tuple[str, ...],
    progress: bool = True,
    load_objects: int = 0,
) -> dict:
    """:func:`time_tracker` under Python's automatic collection (``off``) and under :class:`GcPolicy`
    (``on``), in that order; returns ``{policy: numbers}``, with ``full_collection_ms``: one ``gc.collect()``
    of the loaded tracker's heap under the policy (after ``gc.freeze()`` it walks only what came later)."""
    out = {}
    for name in policies:
        policy = GcPolicy(GcSettings(enabled=name == "on"))
        policy.after_startup()
        try:
            t = time.perf_counter()
            gc.collect()  # what a full collection that lands inside a cycle would cost under this policy
            full_ms = 1e3 * (time.perf_counter() - t)
            out[name] = time_tracker(tracker, states, cycles, policy, load_objects)
            out[name]["full_collection_ms"] = full_ms
        finally:
            policy.close()
        if progress:
            r = out[name]
            print(
                f"gc policy {name}: {r['cycles']} cycles, wall max {r['tracker_ms_max']:.3f} ms "
                f"p99.99 {r['tracker_ms_p99_99']:.3f} ms, CPU max {r['tracker_cpu_ms_max']:.3f} ms "
                f"p99.99 {r['tracker_cpu_ms_p99_99']:.3f} ms, {r['gc_collections_inside_cycles']} collections "
                f"inside cycles ({r['gc_pause_inside_cycles_ms']:.1f} ms), a full collection "
                f"{r['full_collection_ms']:.2f} ms",
                file=sys.stderr,
            )
    return out


#: what ``bench``'s JSON keeps of each GC policy's run (``gc`` section)
_GC_KEYS = (
    "cycles",
    "gc_policy",
    "tracker_ms_p50",
    "tracker_ms_p99",
    "tracker_ms_p99_9",
    "tracker_ms_p99_99",
    "tracker_ms_max",
    "tracker_cpu_ms_p99_99",
    "tracker_cpu_ms_max",
    "worst_cycle",
    "worst_cpu_cycle",
    "gc_collections_inside_cycles",
    "gc_pause_inside_cycles_ms",
    "gc_collections_by_generation",
    "load_objects_per_cycle",
    "full_collection_ms",
    "tracker_ms_max_without_gc_inside",
    "between_cycles_ms_p99",
    "between_cycles_ms_max",
    "between_cycles_cpu_ms_max",
)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; the platform's processor string elsewhere)."""
    import platform

    try:
        for line in FsPath("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def time_mpc(tracker: Tracker, states: list[tuple], m: int) -> dict:
    from .mpc import MPCController

    mpc = MPCController(tracker.ctx, tracker.paths, constraints=tracker.settings.constraints)
    idx = np.linspace(0, len(states) - 1, m).astype(int)
    times, agree = [], 0
    tracker.set_candidates(tracker.paths)
    for i in idx:
        ego, v, lights = states[i]
        t = time.perf_counter()
        dec = mpc.decide(ego, v, lights)
        times.append(time.perf_counter() - t)
        agree += int(dec.chosen == tracker.step(ego, v, lights).chosen)
    p50, p99 = _pct(times, (50, 99))
    return {"mpc_ms_p50": p50, "mpc_ms_p99": p99, "mpc_states": int(m), "same_path_fraction": agree / max(m, 1)}


def time_ros(scenario_file: str, task: str, seconds: float = 8.0, period: float = 0.1) -> dict:
    """Command latency and timer jitter of the real tracker node over DDS on this host.

    planner and tracker run as their own processes (as on the car); this process plays the bridge:
    it publishes ego state, vehicles and lights every ``period`` and listens to commands and diagnostics.
    Latency = command receive time - the command's stamp (the tracker cycle's start) + the ego state's
    own transport time (publish -> receive, measured on a loopback subscription).
    """
    import subprocess

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState, PointCloud2
    from trajectory_msgs.msg import JointTrajectory

    from .msgs import encode_ego_state, encode_lights, encode_vehicles
    from .situation import VehicleArrays

    sc = load_scenario(resolve_config(scenario_file))
    entry = sc.lanes[sc.task(task).entry_lane]
    ego = np.array([*(entry.end - 30 * entry.direction), 0.0, 0.0, entry.heading, 0.0])
    light_states = {g.id: (2, math.inf) for g in sc.spec.signals.groups}
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    ns = f"/bench{os.getpid()}"
    args = ["--ros-args", "-r", f"__ns:={ns}", "-p", f"scenario_file:={scenario_file}", "-p", f"task:={task}"]
    procs = [
        subprocess.Popen([sys.executable, "-m", mod, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for mod in ("idc_planning.planner_node", "idc_control.tracker_node")
    ]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    io = rclpy.create_node("bench_io", context=ctx, namespace=ns)
    lat_cmd, lat_ego, jitter = [], [], []
    clock = io.get_clock()

    def age(m) -> float:
        return (clock.now().nanoseconds - (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)) * 1e-9

    def on_diag(m):
        for st in m.status:
            if st.name.endswith("tracker"):
                kv = {x.key: x.value for x in st.values}
                if kv.get("jitter_ms") and kv.get("shield") != "stop":
                    jitter.append(float(kv["jitter_ms"]) * 1e-3)

    io.create_subscription(JointTrajectory, "idc/control_cmd", lambda m: lat_cmd.append(age(m)), qos)
    io.create_subscription(Odometry, "idc/ego_state", lambda m: lat_ego.append(age(m)), qos)
    io.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    pub_ego = io.create_publisher(Odometry, "idc/ego_state", qos)
    pub_veh = io.create_publisher(PointCloud2, "idc/surrounding_vehicles", qos)
    pub_light = io.create_publisher(JointState, "idc/traffic_lights", qos)
    spinner = _spin_in_thread(io)

    def publish() -> None:
        stamp = clock.now().to_msg()
        pub_ego.publish(encode_ego_state(ego, stamp))
        pub_veh.publish(encode_vehicles(VehicleArrays.empty(), stamp))
        pub_light.publish(encode_lights(light_states, stamp))

    try:
        _publish_and_measure(publish, lat_cmd, (lat_cmd, lat_ego, jitter), seconds, period)
    finally:
        _stop(procs, io, spinner)
    c50, c99 = _pct(lat_cmd, (50, 99)) if lat_cmd else (math.nan, math.nan)
    e50, e99 = _pct(lat_ego, (50, 99)) if lat_ego else (math.nan, math.nan)
    return {
        "ros_latency_ms_p99": c99 + e99,
        "ros_command_latency_ms_p99": c99,
        "ros_ego_transport_ms_p99": e99,
        "ros_command_latency_ms_p50": c50,
        "ros_ego_transport_ms_p50": e50,
        "timer_jitter_ms_p99": _pct(np.abs(jitter), (99,))[0] if jitter else math.nan,
        "ros_commands": len(lat_cmd),
        "ros_seconds": seconds,
    }


def _publish_and_measure(publish, first: list, samples: tuple[list, ...], seconds: float, period: float) -> None:
    """Call ``publish`` every ``period`` [s] for ``seconds`` of measurement. The window opens 1 s after
    ``first`` gets its first sample: process start, discovery, latched inputs and the first cycles are not the
    steady state (a slow node start once put a 32 ms tick into the window); until then ``samples`` are
    cleared. Gives up 30 s after the start if nothing arrives."""
    t_start, measure_from = time.monotonic(), math.inf
    while time.monotonic() < min(measure_from + seconds, t_start + 30.0 + seconds):
        if measure_from == math.inf and first:
            measure_from = time.monotonic() + 1.0
        if time.monotonic() < measure_from:
            for sample in samples:
                sample.clear()
        publish()
        time.sleep(period)


def _spin_in_thread(node):
    """Spin ``node`` (in its own context) on a daemon thread; returns what :func:`_stop` needs."""
    from idc_planning.spin_node import make_executor, spin

    ex = make_executor(node.context)
    ex.add_node(node)
    done = threading.Event()
    th = threading.Thread(target=spin, args=(ex, node.context, done.is_set), daemon=True)
    th.start()
    return ex, done, th


def _stop(procs, node, spinner) -> None:
    """End the benchmark's node processes (never leaving one behind), then its own spinning node."""
    import subprocess

    import rclpy

    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)
    ex, done, th = spinner
    done.set()
    th.join(timeout=5)
    ex.shutdown()
    ctx = node.context
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _echo_node(namespace: str) -> int:
    """The echo process of :func:`time_ros_echo`: republishes ``idc/ego_state`` on ``idc/ego_echo`` as it is."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from idc_planning.spin_node import run_node

    def make():
        node = rclpy.create_node("bench_echo", namespace=namespace)
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Odometry, "idc/ego_echo", qos)
        node.create_subscription(Odometry, "idc/ego_state", pub.publish, qos)
        return node

    return run_node(make, "bench_echo", [])


def time_ros_echo(seconds: float = 8.0, period: float = 0.1) -> dict:
    """Round trip [ms] of an ego-state message through a bare rclpy echo node in its own process: the two
    hops every rclpy tracker pays (bridge -> tracker -> bridge) with nothing computed, same message, QoS and
    executor as the stack's nodes. Below the tracker's own latency goal only if rclpy can meet it here."""
    import subprocess

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from .msgs import encode_ego_state

    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    ns = f"/bench_echo{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "idc_control.bench", "--echo-node", ns],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    io = rclpy.create_node("bench_echo_io", context=ctx, namespace=ns)
    clock = io.get_clock()
    trips: list[float] = []

    def on_echo(m) -> None:
        sent = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        trips.append((clock.now().nanoseconds - sent) * 1e-9)

    io.create_subscription(Odometry, "idc/ego_echo", on_echo, qos)
    pub = io.create_publisher(Odometry, "idc/ego_state", qos)
    spinner = _spin_in_thread(io)
    ego = np.zeros(6)
    try:
        _publish_and_measure(
            lambda: pub.publish(encode_ego_state(ego, clock.now().to_msg())), trips, (trips,), seconds, period
        )
    finally:
        _stop([proc], io, spinner)
    p50, p99 = _pct(trips, (50, 99)) if trips else (math.nan, math.nan)
    return {"ros_echo_round_trip_ms_p50": p50, "ros_echo_round_trip_ms_p99": p99, "ros_echo_messages": len(trips)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m idc_control.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO)
    ap.add_argument("--task", default="left")
    ap.add_argument("--checkpoint", help="default: config/models/<task>.pt")
    ap.add_argument("--states", type=int, default=10000, help="recorded SUMO states timed (default: %(default)s)")
    ap.add_argument("--states-file", help="keep the recorded states in this .npz file, or time the states it holds")
    ap.add_argument(
        "--cycles",
        type=int,
        default=100_000,
        help="tracker cycles timed, the recorded states repeated in order to reach it (default: "
        "%(default)s; at least --states)",
    )
    ap.add_argument(
        "--gc-policy",
        choices=("both", "on", "off"),
        default="both",
        help="garbage collection while timing: off = Python's automatic collection, on = "
        "idc_control.realtime.GcPolicy (frozen start-up heap, collection between cycles), both = "
        "off then on; the headline numbers are the last (default: %(default)s)",
    )
    ap.add_argument(
        "--gc-load",
        type=int,
        default=0,
        metavar="OBJECTS",
        help="container objects allocated between cycles and kept for 100 cycles, as a node's "
        "message traffic (default: %(default)s; 1000 makes the automatic collector run about "
        "every cycle)",
    )
    ap.add_argument("--mpc-states", type=int, default=300, help="states also solved by the MPC (0: skip)")
    ap.add_argument("--ros-seconds", type=float, default=8.0, help="ROS latency/jitter run length (0: skip)")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument(
        "--no-compare-solver",
        dest="compare_solver",
        action="store_false",
        help="skip timing the same states with the shield's other QP solver (daqp / osqp)",
    )
    ap.add_argument("--echo-node", metavar="NAMESPACE", help=argparse.SUPPRESS)  # the echo process itself
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.echo_node:
        return _echo_node(args.echo_node)
    scenario = load_scenario(resolve_config(args.scenario))
    ckpt = args.checkpoint or shipped_model(args.task)
    tracker = load_tracker(ckpt, scenario, args.task)
    tracker.set_candidates(pregenerated_paths(scenario, args.task))
    try:
        states = recorded_states(tracker, args.states, args.states_file)
    except StatesFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    policies = ("off", "on") if args.gc_policy == "both" else (args.gc_policy,)
    by_policy = time_gc_policies(tracker, states, max(args.cycles, len(states)), policies, load_objects=args.gc_load)
    out = dict(by_policy[policies[-1]])
    out["gc"] = {name: {k: r[k] for k in _GC_KEYS} for name, r in by_policy.items()}
    out["shield_solver"] = tracker.settings.shield.solver
    out["cpu_model"] = cpu_model()
    print(json.dumps(out))
    if args.compare_solver:
        other: Literal["daqp", "osqp"] = "osqp" if out["shield_solver"] == "daqp" else "daqp"
        settings = replace(tracker.settings, shield=replace(tracker.settings.shield, solver=other))
        alt_tracker = load_tracker(ckpt, scenario, args.task, settings)
        alt_tracker.set_candidates(tracker.paths)
        alt = time_tracker(alt_tracker, states)
        out.update(
            {
                f"{other}_{k}": alt[k]
                for k in (
                    "tracker_ms_p50",
                    "tracker_ms_p95",
                    "tracker_ms_p99",
                    "tracker_ms_max",
                    "tracker_cpu_ms_p99",
                    "shield_status_counts",
                )
            }
        )
        print(json.dumps({k: v for k, v in out.items() if k.startswith(other)}))
    if args.mpc_states:
        out.update(time_mpc(tracker, states, args.mpc_states))
        out["mpc_over_tracker_p50"] = out["mpc_ms_p50"] / out["tracker_ms_p50"]
        print(
            json.dumps({k: out[k] for k in ("mpc_ms_p50", "mpc_ms_p99", "mpc_over_tracker_p50", "same_path_fraction")})
        )
    if args.ros_seconds:
        out.update(time_ros(str(resolve_config(args.scenario)), args.task, args.ros_seconds))
        out.update(time_ros_echo(args.ros_seconds))
    out["goals"] = {
        "tracker_ms_p99": 0.5,
        "mpc_over_tracker_p50": 100,
        "ros_latency_ms_p99": 2.0,
        "timer_jitter_ms_p99": 1.0,
        "tracker_ms_max": 5.0,
    }
    print(json.dumps(out, indent=2))
    if args.json:
        FsPath(args.json).parent.mkdir(parents=True, exist_ok=True)
        FsPath(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
