"""``python -m idc_control.fuzz``: a fuzz campaign against :meth:`Tracker.step` and the command gate.

Every case is one call, with inputs of one of five kinds (numpy ``Generator``, reproducible from ``--seed``):

* ``realistic``: a state recorded from SUMO as ``idc_control.bench`` records them (or read from its
  ``--states-file``), perturbed: sensor noise on the ego and on every track, tracks dropped, a car standing
  or driving close ahead of the ego, a light changed;
* ``random``: ego and vehicles anywhere in the recorded area, any speed, heading, route and light;
* ``non_finite``: a realistic or random case with NaN / +-inf in some ego or vehicle fields;
* ``out_of_range``: huge or negative speeds, positions 1e6..1e308 m away, headings of 1e9 rad or +2 pi k,
  unknown route indices and light names, no or 500 vehicles, a vehicle on top of the ego, float32 / integer
  arrays, time jumps and clocks going backwards (gate);
* ``malformed``: wrong types (strings, None, dicts, object arrays), wrong shapes, fields of different lengths.

The first four are *well typed*: a call must return, never raise. A malformed call may return (a safe
reaction, e.g. the tracker's controlled stop) or be *refused* with one clear error: a ``ValueError`` or
``TypeError`` with a message; any other exception, or one without a message, is a finding. Every command
returned is checked: finite and within the actuator limits (``VehicleParams.delta_max``, ``a_min``, ``a_max``
for the tracker; the gate's own limits, and its rate limits between consecutive enabled outputs).

The tracker keeps its state from case to case (path selection, segments, last command), as it would over a
sequence of bad cycles; the gate runs sequences of ``GATE_SEQUENCE`` updates on a fresh gate, engaged by a
False -> True edge. The JSON holds the counts by kind and outcome, the cycle times (p50/p99/max), and the
first findings with their case index (the same ``--cases`` / ``--seed`` reproduce them). Exit status 1 if
anything was found.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path as FsPath  # noqa: E402
from typing import Any, Callable, cast  # noqa: E402

import numpy as np  # noqa: E402

from .realtime import GcPolicy  # noqa: E402
from .situation import VehicleArrays  # noqa: E402

KINDS = ("realistic", "random", "non_finite", "out_of_range", "malformed")
#: share of each kind among the cases
KIND_WEIGHTS = (0.35, 0.15, 0.2, 0.15, 0.15)
LIGHTS = ("red", "yellow", "green")
GATE_SEQUENCE = 100  # gate updates per fresh gate
FINDINGS_KEPT = 25  # findings kept in the JSON (all are counted)
TOLERANCE = 1e-9  # slack of the limit checks [rad, m/s^2]


@dataclass(frozen=True)
class Limits:
    """Actuator limits a command must keep: front-wheel angle [rad], acceleration [m/s^2]."""

    delta_max: float
    a_min: float
    a_max: float

    @classmethod
    def of_vehicle(cls, p) -> "Limits":
        return cls(float(p.delta_max), float(p.a_min), float(p.a_max))


def command_problem(command: Any, limits: Limits) -> str | None:
    """Why ``command`` ([front-wheel angle rad, acceleration m/s^2]) is not a valid command, or None:
    ``non_finite`` or ``out_of_limits`` (also a wrong shape)."""
    try:
        c = np.asarray(command, dtype=float)
    except (TypeError, ValueError):
        return "out_of_limits"
    if c.shape != (2,):
        return "out_of_limits"
    if not np.isfinite(c).all():
        return "non_finite"
    if abs(c[0]) > limits.delta_max + TOLERANCE or not limits.a_min - TOLERANCE <= c[1] <= limits.a_max + TOLERANCE:
        return "out_of_limits"
    return None


@dataclass
class Case:
    """One fuzz input: its kind, what was done to it, the call's arguments, whether they are well typed."""

    kind: str
    what: str
    args: tuple
    well_typed: bool = True


@dataclass
class Campaign:
    """Outcome counters of one target's campaign."""

    target: str
    limits: Limits
    cases: int = 0
    by_kind: dict[str, dict[str, int]] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)  # malformed input refused, by exception type
    escaped: dict[str, int] = field(default_factory=dict)  # well-typed input that raised, by exception type
    bad_refusals: dict[str, int] = field(default_factory=dict)  # malformed input refused badly, by type
    non_finite_commands: int = 0
    out_of_limit_commands: int = 0
    malformed: dict[str, dict[str, int]] = field(default_factory=dict)  # outcomes by malformed input
    extra: dict[str, int] = field(default_factory=dict)  # target-specific counters
    findings: list[dict] = field(default_factory=list)
    times: list[float] = field(default_factory=list)  # [s] per call
    kinds: list[str] = field(default_factory=list)  # the kind of each call
    cpu_times: list[float] = field(default_factory=list)  # [s] thread CPU time per call (NaN: not measured)

    def count(self, kind: str, outcome: str) -> None:
        d = self.by_kind.setdefault(kind, {})
        d[outcome] = d.get(outcome, 0) + 1

    def finding(self, index: int, case: Case, problem: str, detail: str = "") -> None:
        if len(self.findings) < FINDINGS_KEPT:
            self.findings.append(
                {"case": index, "kind": case.kind, "what": case.what, "problem": problem, "detail": detail[:300]}
            )

    def record(
        self,
        index: int,
        case: Case,
        result: Any = None,
        error: BaseException | None = None,
        command: Any = None,
        seconds: float = 0.0,
        cpu_seconds: float = math.nan,
    ) -> str:
        """Count one call's outcome (its wall and thread CPU time [s]); returns it (``accepted``, ``refused``,
        ``escaped``, ``bad_refusal``, ``non_finite``, ``out_of_limits``)."""
        self.cases += 1
        self.times.append(seconds)
        self.cpu_times.append(cpu_seconds)
        self.kinds.append(case.kind)
        if error is not None:
            name = type(error).__name__
            if case.well_typed:
                outcome, bucket = "escaped", self.escaped
                self.finding(index, case, "exception on well-typed input", f"{name}: {error}")
            elif isinstance(error, (ValueError, TypeError)) and str(error).strip():
                outcome, bucket = "refused", self.refused
            else:
                outcome, bucket = "bad_refusal", self.bad_refusals
                self.finding(index, case, "refusal not a ValueError / TypeError with a message", f"{name}: {error}")
            bucket[name] = bucket.get(name, 0) + 1
        else:
            outcome = command_problem(command, self.limits) or "accepted"
            if outcome == "non_finite":
                self.non_finite_commands += 1
            elif outcome == "out_of_limits":
                self.out_of_limit_commands += 1
            if outcome != "accepted":
                self.finding(index, case, f"command {outcome}", repr(np.asarray(command).tolist()))
        self.count(case.kind, outcome)
        if not case.well_typed:
            d = self.malformed.setdefault(case.what, {})
            d[outcome] = d.get(outcome, 0) + 1
        return outcome

    @property
    def findings_count(self) -> int:
        return (
            sum(self.escaped.values())
            + sum(self.bad_refusals.values())
            + self.non_finite_commands
            + self.out_of_limit_commands
            + sum(v for k, v in self.extra.items() if k in FINDING_COUNTERS)
        )

    def summary(self, wall_s: float) -> dict:
        t = np.asarray(self.times) * 1e3
        p50, p99 = np.percentile(t, (50, 99)) if len(t) else (math.nan, math.nan)
        kinds, cpu = np.asarray(self.kinds), np.asarray(self.cpu_times) * 1e3
        by_kind = {
            k: {"p99": float(np.percentile(t[kinds == k], 99)), "max": float(t[kinds == k].max())}
            for k in KINDS
            if (kinds == k).any()
        }
        return {
            "target": self.target,
            "cases": self.cases,
            "findings": self.findings_count,
            "escaped": self.escaped,
            "refused": self.refused,
            "bad_refusals": self.bad_refusals,
            "non_finite_commands": self.non_finite_commands,
            "out_of_limit_commands": self.out_of_limit_commands,
            **self.extra,
            "by_kind": self.by_kind,
            "malformed": self.malformed,
            "limits": vars(self.limits),
            "cycle_ms": {"p50": float(p50), "p99": float(p99), "max": float(t.max()) if len(t) else math.nan},
            "cycle_ms_by_kind": by_kind,
            "cycle_cpu_ms": {
                "p50": float(np.nanpercentile(cpu, 50)),
                "p99": float(np.nanpercentile(cpu, 99)),
                "max": float(np.nanmax(cpu)),
            }
            if np.isfinite(cpu).any()
            else {},
            "wall_s": wall_s,
            "cases_per_s": self.cases / wall_s if wall_s > 0 else math.nan,
            "first_findings": self.findings,
        }


#: target-specific counters that are findings
FINDING_COUNTERS = ("rate_violations", "engaged_by_non_bool")


# -- tracker cases


class TrackerCases:
    """Generator of :meth:`Tracker.step` cases around recorded states (ego, vehicles, lights)."""

    def __init__(self, states: list[tuple], n_routes: int, light_groups: list[str], rng: np.random.Generator):
        if not states:
            raise ValueError("TrackerCases: no recorded states to start from")
        self.states, self.n_routes, self.groups, self.rng = states, n_routes, list(light_groups), rng
        xy = np.array([s[0][:2] for s in states])
        self.lo, self.hi = xy.min(0) - 20.0, xy.max(0) + 20.0

    def __call__(self) -> Case:
        kind = KINDS[int(self.rng.choice(len(KINDS), p=KIND_WEIGHTS))]
        return getattr(self, kind)()

    # well typed

    def realistic(self) -> Case:
        r = self.rng
        ego0, v, lights = self.states[int(r.integers(len(self.states)))]
        ego = np.asarray(ego0, float).copy()
        ego[:2] += r.normal(0.0, 0.3, 2)
        ego[2] = max(0.0, ego[2] + r.normal(0.0, 0.5))
        ego[3:] += r.normal(0.0, (0.05, 0.05, 0.05))
        n = len(v)
        keep = r.random(n) > 0.1
        m = int(keep.sum())
        x = np.asarray(v.x, float)[keep] + r.normal(0, 0.3, m)
        y = np.asarray(v.y, float)[keep] + r.normal(0, 0.3, m)
        speed = np.maximum(0.0, np.asarray(v.speed, float)[keep] + r.normal(0, 0.3, m))
        heading = np.asarray(v.heading, float)[keep] + r.normal(0, 0.03, m)
        route = np.asarray(v.route, np.int64)[keep]
        what = "noise"
        if r.random() < 0.3:  # a car close ahead of the ego, standing or slower
            d = r.uniform(3.0, 30.0)
            x = np.append(x, ego[0] + d * math.cos(ego[4]) + r.normal(0, 0.5))
            y = np.append(y, ego[1] + d * math.sin(ego[4]) + r.normal(0, 0.5))
            speed = np.append(speed, 0.0 if r.random() < 0.5 else r.uniform(0, ego[2] + 1))
            heading = np.append(heading, ego[4] + r.normal(0, 0.2))
            route = np.append(route, int(r.integers(-1, self.n_routes)))
            what = f"noise, car {d:.1f} m ahead"
        lights = dict(lights)
        if self.groups and r.random() < 0.1:
            lights[self.groups[int(r.integers(len(self.groups)))]] = LIGHTS[int(r.integers(3))]
            what += ", light changed"
        m = len(x)
        return Case(
            "realistic",
            what,
            (ego, VehicleArrays(x, y, heading, speed, route, np.full(m, 4.8), np.full(m, 1.8)), lights),
        )

    def random(self) -> Case:
        r = self.rng
        xy = r.uniform(self.lo, self.hi)
        ego = np.array(
            [xy[0], xy[1], r.uniform(0, 15), r.normal(0, 0.3), r.uniform(-math.pi, math.pi), r.normal(0, 0.2)]
        )
        m = int(r.integers(0, 40))
        pts = r.uniform(self.lo, self.hi, (m, 2))
        v = VehicleArrays(
            pts[:, 0],
            pts[:, 1],
            r.uniform(-math.pi, math.pi, m),
            r.uniform(0, 20, m),
            r.integers(-1, self.n_routes, m),
            r.uniform(3, 12, m),
            r.uniform(1.5, 2.6, m),
        )
        lights = {g: LIGHTS[int(r.integers(3))] for g in self.groups}
        return Case("random", f"{m} vehicles anywhere", (ego, v, lights))

    def non_finite(self) -> Case:
        r = self.rng
        base = self.realistic() if r.random() < 0.7 else self.random()
        ego, v, lights = base.args
        ego = ego.copy()
        fields = {
            f: np.array(getattr(v, f), dtype=float) for f in ("x", "y", "heading", "speed", "route", "length", "width")
        }
        bad = (math.nan, math.inf, -math.inf)
        hits = []
        for _ in range(int(r.integers(1, 4))):
            val = bad[int(r.integers(3))]
            if r.random() < 0.3 or not len(v):
                j = int(r.integers(6))
                ego[j] = val
                hits.append(f"ego[{j}]={val}")
            else:
                f = ("x", "y", "heading", "speed", "route", "length", "width")[int(r.integers(7))]
                i = int(r.integers(len(v)))
                fields[f][i] = val
                hits.append(f"{f}[{i}]={val}")
        return Case(
            "non_finite",
            ", ".join(hits),
            (
                ego,
                VehicleArrays(
                    fields["x"],
                    fields["y"],
                    fields["heading"],
                    fields["speed"],
                    fields["route"],
                    fields["length"],
                    fields["width"],
                ),
                lights,
            ),
        )

    def out_of_range(self) -> Case:
        r = self.rng
        ego, v, lights = self.realistic().args
        ego = ego.copy()
        f = {k: np.array(getattr(v, k), dtype=float) for k in ("x", "y", "heading", "speed", "length", "width")}
        route = np.asarray(v.route, np.int64).copy()
        n = len(route)
        choice = int(r.integers(16))
        huge = (1e6, -1e9, 1e12, 1e308, -1e308, 5e-324)[int(r.integers(6))]
        what = ""
        if choice == 0:
            ego[int(r.integers(2))] = huge
            what = f"ego position {huge:g}"
        elif choice == 1:
            ego[2] = (-5.0, 30.0, 1e9, -1e9)[int(r.integers(4))]
            what = f"ego speed {ego[2]:g}"
        elif choice == 2:
            ego[3], ego[5] = r.uniform(-20, 20), r.uniform(-20, 20)
            what = "ego lateral speed / yaw rate"
        elif choice == 3:
            k = int(r.integers(-1000, 1000))
            ego[4] = ego[4] + 2 * math.pi * k if r.random() < 0.5 else (1e9, -1e9, 1e300)[int(r.integers(3))]
            what = f"ego heading {ego[4]:g}"
        elif choice == 4 and n:
            i = int(r.integers(n))
            f[("x", "y")[int(r.integers(2))]][i] = huge
            what = f"vehicle position {huge:g}"
        elif choice == 5 and n:
            f["speed"][int(r.integers(n))] = (-50.0, 1e5, 1e308, -1e-300)[int(r.integers(4))]
            what = "vehicle speed"
        elif choice == 6 and n:
            i = int(r.integers(n))
            f["heading"][i] = (
                f["heading"][i] + 2 * math.pi * int(r.integers(-1000, 1000))
                if r.random() < 0.5
                else (1e9, -1e300)[int(r.integers(2))]
            )
            what = "vehicle heading"
        elif choice == 7 and n:
            route[int(r.integers(n))] = (999, -7, 2**40, -(2**62))[int(r.integers(4))]
            what = "vehicle route index"
        elif choice == 8 and n:
            f[("length", "width")[int(r.integers(2))]][int(r.integers(n))] = (0.0, -3.0, 1e6)[int(r.integers(3))]
            what = "vehicle size"
        elif choice == 9:
            key = self.groups[int(r.integers(len(self.groups)))] if self.groups else "ns"
            lights = {**lights, key: ("blue", "", "RED", "green ", "off")[int(r.integers(5))]}
            what = "unknown light value"
        elif choice == 10:
            lights = {} if r.random() < 0.5 else {**lights, "nonexistent_group": "green"}
            what = "missing / extra light groups"
        elif choice == 11:
            m = 500
            pts = r.uniform(self.lo, self.hi, (m, 2))
            return Case(
                "out_of_range",
                "500 vehicles",
                (
                    ego,
                    VehicleArrays(
                        pts[:, 0], pts[:, 1], r.uniform(-4, 4, m), r.uniform(0, 30, m), r.integers(-1, self.n_routes, m)
                    ),
                    lights,
                ),
            )
        elif choice == 12:
            return Case("out_of_range", "no vehicles", (ego, VehicleArrays.empty(), lights))
        elif choice == 13:  # a vehicle on top of the ego
            v2 = VehicleArrays(
                np.append(f["x"], ego[0] + r.normal(0, 0.5)),
                np.append(f["y"], ego[1]),
                np.append(f["heading"], r.uniform(-math.pi, math.pi)),
                np.append(f["speed"], r.uniform(0, 5)),
                np.append(route, -1),
            )
            return Case("out_of_range", "vehicle overlapping the ego", (ego, v2, lights))
        elif choice == 14:  # other numeric dtypes
            dt = (np.float32, np.int32, np.int64, np.float16)[int(r.integers(4))]
            with np.errstate(over="ignore", invalid="ignore"):
                v2 = VehicleArrays(
                    f["x"].astype(dt),
                    f["y"].astype(dt),
                    f["heading"].astype(dt),
                    f["speed"].astype(dt),
                    route.astype(dt),
                )
            return Case("out_of_range", f"vehicle fields as {np.dtype(dt).name}", (ego.astype(np.float32), v2, lights))
        else:
            ego = ego.tolist()
            what = "ego as a list"
        return Case(
            "out_of_range",
            what or "unchanged",
            (ego, VehicleArrays(f["x"], f["y"], f["heading"], f["speed"], route, f["length"], f["width"]), lights),
        )

    # wrong types

    def malformed(self) -> Case:
        r = self.rng
        ego, v, lights = self.realistic().args
        n = len(v)
        choice = int(r.integers(16))
        x = np.asarray(v.x)
        if choice == 0:
            return _bad("ego as strings", np.array(["1.0"] * 6), v, lights)
        if choice == 1:
            return _bad("ego None", None, v, lights)
        if choice == 2:
            return _bad("ego of 5 values", ego[:5], v, lights)
        if choice == 3:
            return _bad("ego of shape (6, 1)", ego[:, None], v, lights)
        if choice == 4:
            return _bad("ego object array", np.array([*ego[:5], None], dtype=object), v, lights)
        if choice == 5:
            return _bad("vehicles None", ego, None, lights)
        if choice == 6:
            return _bad("vehicles a dict", ego, {"x": x}, lights)
        if choice == 7:
            return _bad(
                "vehicle x as strings", ego, VehicleArrays(x.astype(str), v.y, v.heading, v.speed, v.route), lights
            )
        if choice == 8:
            return _bad("vehicle y None", ego, VehicleArrays(x, cast(Any, None), v.heading, v.speed, v.route), lights)
        if choice == 9:
            return _bad(
                "vehicle fields of different lengths",
                ego,
                VehicleArrays(np.append(x, 1.0), v.y, v.heading, v.speed, v.route),
                lights,
            )
        if choice == 10:
            return _bad(
                "vehicle speed 2-D",
                ego,
                VehicleArrays(x, v.y, v.heading, np.asarray(v.speed)[:, None], v.route),
                lights,
            )
        if choice == 11:
            return _bad(
                "vehicle heading object array",
                ego,
                VehicleArrays(
                    x,
                    v.y,
                    np.array([None] * n + [1.0], dtype=object)[:n] if n else np.array([None], dtype=object),
                    v.speed,
                    v.route,
                ),
                lights,
            )
        if choice == 12:
            return _bad(
                "routes as strings",
                ego,
                VehicleArrays(x, v.y, v.heading, v.speed, np.array(["dl"] * n, dtype=str)),
                lights,
            )
        if choice == 13:
            return _bad("lights None", ego, v, None)
        if choice == 14:
            return _bad("lights a list", ego, v, list(lights.items()))
        return _bad("light values not strings", ego, v, {k: (2, None, 1.5)[i % 3] for i, k in enumerate(lights)})


def _bad(what: str, *args) -> Case:
    return Case("malformed", what, tuple(args), well_typed=False)


def fuzz_tracker(
    tracker,
    states: list[tuple],
    cases: int,
    seed: int,
    progress: bool = True,
    limits: Limits | None = None,
    gc_policy: GcPolicy | None = None,
    max_seconds: float = math.inf,
) -> Campaign:
    """``cases`` :meth:`Tracker.step` calls on generated inputs (:class:`TrackerCases`), counted; fewer if
    ``max_seconds`` [s] of wall time run out first."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    ctx = tracker.ctx
    gen = TrackerCases(states, len(ctx.scenario.routes), [g.id for g in ctx.scenario.spec.signals.groups], rng)
    camp = Campaign("tracker", limits or Limits.of_vehicle(ctx.vehicle))
    policy = gc_policy or GcPolicy()
    policy.after_startup()
    statuses: dict[str, int] = {}
    end = time.monotonic() + max_seconds
    try:
        for i in tqdm(range(cases), desc="fuzz tracker", disable=not progress, mininterval=1.0):
            if i % 100 == 0 and time.monotonic() > end:
                break
            case = gen()
            run_tracker_case(tracker, case, camp, i, policy, statuses)
            if rng.random() < 0.01:
                tracker.reset()  # a new drive now and then
    finally:
        policy.close()
    camp.extra["gc_inside_cycles"] = policy.collections_in_cycle
    camp.extra.update({f"shield_{k}": v for k, v in sorted(statuses.items())})
    return camp


def run_tracker_case(
    tracker,
    case: Case,
    camp: Campaign,
    index: int = 0,
    policy: GcPolicy | None = None,
    statuses: dict[str, int] | None = None,
) -> str:
    """One :meth:`Tracker.step` call of ``case``, counted in ``camp``; returns its outcome."""
    policy = policy or GcPolicy()
    err, cmd, dec = None, None, None
    with policy.cycle():
        c, t = time.thread_time(), time.perf_counter()
        try:
            dec = tracker.step(*case.args)
            cmd = dec.command
        except Exception as e:  # noqa: BLE001 -- counting what escapes is the point
            err = e
        dt, dc = time.perf_counter() - t, time.thread_time() - c
    policy.between_cycles()
    if dec is not None and statuses is not None:
        statuses[dec.shield_status] = statuses.get(dec.shield_status, 0) + 1
    outcome = camp.record(index, case, dec, err, cmd, dt, dc)
    if dec is not None and not case.well_typed and dec.shield_status == "stop":
        d = camp.malformed[case.what]
        d["of which stop"] = d.get("of which stop", 0) + 1  # accepted as a controlled stop: a safe reaction
    return outcome


# -- gate cases


class GateFuzzer:
    """Sequences of :meth:`CommandGate.update` calls on fresh gates, checked after every call: the output
    finite, within the gate's limits, and (both outputs enabled) within its rate limits of the previous one
    (a stop for a broken clock ramps at least ``fault_step_s`` per update, as the gate documents); an
    output enabled from a disabled one by an ``engaged`` that is not a bool is counted too. Where the gate
    takes a command ``stamp`` and the node ``clock``, they are fuzzed as well (stamps of 1970, an hour
    ahead, NaN; a clock going backwards)."""

    def __init__(self, rng: np.random.Generator, settings=None, gate_settings=None) -> None:
        """``settings``: the limits checked (default: the gate's defaults); ``gate_settings``: those the gates
        are built with (default: ``settings``)."""
        import inspect

        from idc_bridge.command_gate import CommandGate, GateSettings

        self.rng = rng
        self.settings = settings or GateSettings()
        built = gate_settings or self.settings
        self._new_gate: Callable[[], Any] = lambda: CommandGate(built)
        params = inspect.signature(CommandGate.update).parameters
        self.stamped = "stamp" in params and "clock" in params
        s = self.settings
        self.limits = Limits(s.max_front_wheel_angle_rad, s.a_min_mps2, s.a_max_mps2)
        self.gate: CommandGate | None = None
        self.refused: dict[str, int] = {}  # the gates' own refusal counters, summed over gates
        self.k = 0
        self.now = 0.0
        self.prev: Any = None  # the last output
        self.prev_t: float | None = None  # the last finite, float clock value of a call that returned

    def _fresh_gate(self) -> None:
        for key, n in dict(getattr(self.gate, "refused", {}) or {}).items():
            self.refused[key] = self.refused.get(key, 0) + int(n)
        self.gate, self.k, self.prev, self.prev_t = self._new_gate(), 0, None, None
        self.now = float(self.rng.uniform(0, 1e5))

    def case(self) -> Case:
        r = self.rng
        if self.gate is None or self.k >= GATE_SEQUENCE:
            self._fresh_gate()
        self.k += 1
        self.now += 0.02 + r.normal(0, 0.002)
        engaged: bool | np.bool_ = self.k > 2 and r.random() > 0.02
        cmd: tuple[float, float] | None  # None: no command (a random case)
        cmd = (float(r.uniform(-0.3, 0.3)), float(r.uniform(-2.5, 1.2)))
        meas = float(r.uniform(-0.4, 0.4)) if r.random() < 0.5 else None
        kw: dict[str, Any] = (
            {"stamp": self.now - float(r.uniform(0.0, 0.05)), "clock": self.now} if self.stamped else {}
        )
        kind = KINDS[int(r.choice(len(KINDS), p=KIND_WEIGHTS))]
        now: Any = self.now
        what = "command"
        if kind == "random":
            cmd = None if r.random() < 0.2 else (float(r.uniform(-1, 1)), float(r.uniform(-6, 4)))
            engaged = bool(r.random() < 0.9)
            if r.random() < 0.1:
                engaged = np.bool_(engaged)
            what = "random command / engage"
        elif kind == "non_finite":
            bad = (math.nan, math.inf, -math.inf)[int(r.integers(3))]
            j = int(r.integers(6 if self.stamped else 4))
            if j == 0:
                now = bad
            elif j == 1:
                cmd = (bad, cmd[1])
            elif j == 2:
                cmd = (cmd[0], bad)
            elif j == 3:
                meas = bad
            else:
                kw[("stamp", "clock")[j - 4]] = bad
            what = f"{('clock', 'delta', 'a', 'measured delta', 'stamp', 'node clock')[j]} {bad}"
        elif kind == "out_of_range":
            j = int(r.integers(8 if self.stamped else 5))
            if j == 0:
                self.now -= float(r.uniform(0.01, 10.0))
                now, what = self.now, "clock backwards"
            elif j == 1:
                self.now += float(r.uniform(1.0, 1e6))
                now, what = self.now, "clock jump"
            elif j == 2:
                now, what = self.now - 0.02, "clock frozen"
                self.now -= 0.02
            elif j == 3:
                cmd = (float(r.choice((1e9, -1e9, 1e308))), float(r.choice((1e9, -1e308, 50.0))))
                what = "huge command"
            elif j == 4:
                meas, what = float(r.choice((1e9, -7.0))), "huge measured delta"
            elif j == 5:
                kw["stamp"], what = float(r.choice((0.0, 1.0, self.now - 3600.0))), "stamp from 1970 / an hour ago"
            elif j == 6:
                kw["stamp"], what = self.now + float(r.choice((0.5, 3600.0))), "stamp in the future"
            else:
                kw["clock"], what = self.now - float(r.uniform(0.5, 100.0)), "node clock backwards"
        elif kind == "malformed":
            j = int(r.integers(10))
            if j <= 2:
                bad_engaged = ("false", "true", None, 1, "0", [True])[int(r.integers(6))]
                was = " (was enabled)" if self.prev is not None and self.prev.enable else ""
                return Case("malformed", f"engaged {bad_engaged!r}{was}", (now, cmd, bad_engaged, meas, kw), False)
            bad_cmd = ("0.1", (0.1, 0.2, 0.3), 0.5, (None, None), ("0.1", "0.2"), {"a": 1}, [np.nan])
            if j <= 6:
                c = bad_cmd[int(r.integers(len(bad_cmd)))]
                return Case("malformed", f"command {c!r}", (now, c, engaged, meas, kw), False)
            if j <= 8:
                clock = ("12.5", None, [1.0])[int(r.integers(3))]
                return Case("malformed", f"clock {clock!r}", (clock, cmd, engaged, meas, kw), False)
            return Case("malformed", "measured delta 'x'", (now, cmd, engaged, "x", kw), False)
        return Case(kind, what, (now, cmd, engaged, meas, kw))

    def run(self, index: int, case: Case, camp: Campaign) -> str:
        """One update of ``case`` on the current gate, checked and counted."""
        now, cmd, engaged, meas, kw = case.args
        err, out = None, None
        if self.gate is None:
            raise RuntimeError("GateFuzzer.run before case(): no gate to update")
        t = time.perf_counter()
        try:
            out = self.gate.update(now, cmd, engaged, meas, **kw)
        except Exception as e:  # noqa: BLE001 -- counting what escapes is the point
            err = e
        dt = time.perf_counter() - t
        outcome = camp.record(index, case, out, err, None if out is None else (out.delta, out.a), dt)
        if out is None:
            self.prev, self.prev_t = None, None  # the gate's view of time is unknown after a refusal
            return outcome
        s = self.settings
        clock = now if isinstance(now, float) and math.isfinite(now) else None
        if self.prev is not None and self.prev.enable and out.enable and self.prev_t is not None:
            step = min(max((clock if clock is not None else self.prev_t) - self.prev_t, 0.0), s.max_step_s)
            a_step = max(step, getattr(s, "fault_step_s", 0.0)) if out.state == "STOPPING" else step
            if (
                abs(out.delta - self.prev.delta) > s.max_angle_rate_rps * step + TOLERANCE
                or abs(out.a - self.prev.a) > s.max_jerk_mps3 * a_step + TOLERANCE
            ):
                camp.extra["rate_violations"] = camp.extra.get("rate_violations", 0) + 1
                camp.finding(
                    index,
                    case,
                    "rate limit",
                    f"{self.prev.delta, self.prev.a} -> {out.delta, out.a} in {step} s ({out.state}: {out.reason})",
                )
        if (
            not isinstance(engaged, (bool, np.bool_))
            and out.enable
            and out.state == "ENGAGED"
            and not (self.prev is not None and self.prev.enable)
        ):
            camp.extra["engaged_by_non_bool"] = camp.extra.get("engaged_by_non_bool", 0) + 1
            camp.finding(index, case, "engaged by a non-bool", repr(engaged))
        self.prev = out
        if not case.well_typed:
            self.prev_t = None  # what the gate made of a malformed clock is its own business: no rate check next
        elif clock is not None:
            self.prev_t = clock
        return outcome


def fuzz_gate(
    cases: int, seed: int, progress: bool = True, settings=None, gate_settings=None, max_seconds: float = math.inf
) -> Campaign:
    """``cases`` :meth:`CommandGate.update` calls (:class:`GateFuzzer`), counted; fewer if ``max_seconds``
    [s] of wall time run out first."""
    from tqdm import tqdm

    fz = GateFuzzer(np.random.default_rng(seed), settings, gate_settings)
    camp = Campaign("gate", fz.limits, extra={"rate_violations": 0, "engaged_by_non_bool": 0})
    end = time.monotonic() + max_seconds
    for i in tqdm(range(cases), desc="fuzz gate", disable=not progress, mininterval=1.0):
        if i % 1000 == 0 and time.monotonic() > end:
            break
        fz.run(i, fz.case(), camp)
    fz._fresh_gate()
    camp.extra.update({f"gate_refused_{k}": v for k, v in sorted(fz.refused.items())})
    return camp


# -- the command


def realistic_states(tracker, n: int, seed: int, path: str | None, progress: bool) -> list[tuple]:
    """Recorded SUMO states to perturb: those in ``path`` (a bench ``--states-file``) or ``n`` new ones."""
    from .bench import load_states, record_states

    if path:
        return load_states(path)[0]
    return record_states(tracker, n, seed, progress)


def main(argv: list[str] | None = None) -> int:
    from .bench import StatesFileError, cpu_model

    ap = argparse.ArgumentParser(prog="python -m idc_control.fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10_000, help="calls per target (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the counts here")
    ap.add_argument("--target", choices=("tracker", "gate", "all"), default="all")
    ap.add_argument("--scenario", default=None, help="default: the embedded crossroad")
    ap.add_argument("--task", default="left")
    ap.add_argument("--checkpoint", help="default: config/models/<task>.pt")
    ap.add_argument("--settings", help="a tracker.yaml (default: the shipped config/tracker.yaml)")
    ap.add_argument("--states", type=int, default=2000, help="SUMO states recorded to perturb (default: %(default)s)")
    ap.add_argument("--states-file", help="perturb the states of this bench --states-file (.npz) instead")
    ap.add_argument(
        "--max-seconds",
        type=float,
        default=math.inf,
        help="stop a target's campaign after this much wall time [s], reporting the cases done",
    )
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    args = ap.parse_args(argv)
    if args.cases < 1:
        ap.error(f"--cases {args.cases}: need at least 1")
    out: dict[str, Any] = {"seed": args.seed, "cases": args.cases, "target": args.target, "cpu_model": cpu_model()}
    camps = []
    if args.target in ("gate", "all"):
        t = time.perf_counter()
        camp = fuzz_gate(args.cases, args.seed, args.progress, max_seconds=args.max_seconds)
        out["gate"] = camp.summary(time.perf_counter() - t)
        camps.append(camp)
    if args.target in ("tracker", "all"):
        from idc_planning.planner import pregenerated_paths
        from idc_planning.resources import DEFAULT_SCENARIO, config_dir, resolve_config
        from idc_planning.scenario import load_scenario

        from .checkpoint import shipped_model
        from .tracker import TrackerSettings, load_tracker, load_tracker_settings

        scenario = load_scenario(resolve_config(args.scenario or DEFAULT_SCENARIO))
        settings_file = args.settings or config_dir("idc_control") / "tracker.yaml"
        settings = load_tracker_settings(settings_file) if FsPath(settings_file).exists() else TrackerSettings()
        tracker = load_tracker(args.checkpoint or shipped_model(args.task), scenario, args.task, settings)
        tracker.set_candidates(pregenerated_paths(scenario, args.task))
        try:
            states = realistic_states(tracker, args.states, args.seed, args.states_file, args.progress)
        except StatesFileError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        tracker.reset()
        tracker.set_candidates(tracker.paths)
        t = time.perf_counter()
        camp = fuzz_tracker(tracker, states, args.cases, args.seed, args.progress, max_seconds=args.max_seconds)
        out["tracker"] = camp.summary(time.perf_counter() - t)
        out["tracker"]["input_counts"] = dict(getattr(tracker, "input_counts", {}))
        out["tracker"]["realistic_states"] = len(states)
        camps.append(camp)
    out["findings"] = sum(c.findings_count for c in camps)
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json:
        FsPath(args.json).parent.mkdir(parents=True, exist_ok=True)
        FsPath(args.json).write_text(text)
    return 1 if out["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
