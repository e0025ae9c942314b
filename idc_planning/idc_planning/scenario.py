"""The intersection as data: arms, lanes, junction box, signals, traffic flows and driving tasks.

A scenario YAML (``config/scenarios/<name>.yaml``) is parsed into immutable, validated objects. Everything
geometric (lane centrelines, stop lines, routes, turn radii) is derived here, once, and used by the
planner, the SUMO network generator, the observation encoder and the evaluation.

Frame: ``map`` = origin at the junction centre, x east, y north, right-hand traffic. An arm is a straight
road leaving the junction in direction ``direction_deg`` (counter-clockwise from +x). Inbound lanes lie to
the right of the inbound travel direction, numbered from the median outward (lane 0 = innermost);
outbound lanes lie on the other side of the median, also numbered from the median.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal, Mapping, NoReturn

import numpy as np

from .settings import SettingsError, from_mapping, load_yaml, setting, to_mapping

Movement = Literal["left", "straight", "right"]
LightState = Literal["red", "yellow", "green"]
#: Integer light codes used on ``/idc/traffic_lights`` and in the observation.
LIGHT_CODE = {"red": 0, "yellow": 1, "green": 2}
#: Light code -> name (the inverse of :data:`LIGHT_CODE`).
CODE_LIGHT = {v: k for k, v in LIGHT_CODE.items()}


class ScenarioError(SettingsError):
    """A scenario file is inconsistent (unknown lane, lane leading nowhere, ...)."""


# ----------------------------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class GeodeticOrigin:
    latitude_deg: float = setting(ge=-90.0, le=90.0, doc="WGS-84 latitude of the map origin [deg]")
    longitude_deg: float = setting(ge=-180.0, le=180.0, doc="WGS-84 longitude of the map origin [deg]")
    altitude_m: float = setting(0.0, doc="ellipsoidal height of the map origin [m]")


@dataclass(frozen=True)
class InboundLaneSpec:
    movements: tuple[Movement, ...] = setting(doc="movements allowed from this lane")
    width_m: float = setting(3.75, gt=1.5, le=6.0, doc="lane width [m]")


@dataclass(frozen=True)
class OutboundLaneSpec:
    width_m: float = setting(3.75, gt=1.5, le=6.0, doc="lane width [m]")


@dataclass(frozen=True)
class ArmSpec:
    id: str = setting(doc="arm name, e.g. south")
    code: str = setting(doc="one-letter route code of the arm (d/r/u/l in the paper's code)")
    direction_deg: float = setting(ge=-180.0, le=360.0, doc="direction pointing away from the junction [deg]")
    stop_line_m: float = setting(gt=0.0, doc="distance of the stop line (and of the exit line) from the centre [m]")
    length_m: float = setting(gt=10.0, doc="arm length beyond the stop line [m]")
    lanes_in: tuple[InboundLaneSpec, ...] = setting(doc="inbound lanes, from the median outward")
    lanes_out: tuple[OutboundLaneSpec, ...] = setting(doc="outbound lanes, from the median outward")


@dataclass(frozen=True)
class JunctionSpec:
    x_range_m: tuple[float, float] = setting(doc="junction box extent along x [m]")
    y_range_m: tuple[float, float] = setting(doc="junction box extent along y [m]")


@dataclass(frozen=True)
class SignalGroupSpec:
    id: str = setting(doc="signal group id, as published on /idc/traffic_lights")
    movements: tuple[str, ...] = setting(doc="controlled movements as '<arm>.<movement>'")


@dataclass(frozen=True)
class SignalPhaseSpec:
    duration_s: float = setting(gt=0.0, doc="phase duration [s]")
    states: dict[str, LightState] = setting(doc="state of every signal group in this phase")


@dataclass(frozen=True)
class SignalSpec:
    groups: tuple[SignalGroupSpec, ...]
    plan: tuple[SignalPhaseSpec, ...]
    offset_s: float = setting(0.0, ge=0.0, doc="time into the cycle at simulation start [s]")


@dataclass(frozen=True)
class VehicleTypeSpec:
    length_m: float = setting(4.8, gt=0.0, doc="vehicle length [m]")
    width_m: float = setting(2.0, gt=0.0, doc="vehicle width [m]")
    max_speed_mps: float = setting(8.0, gt=0.0, doc="maximum speed [m/s]")
    accel_mps2: float = setting(2.6, gt=0.0, doc="SUMO accel [m/s^2]")
    decel_mps2: float = setting(4.5, gt=0.0, doc="SUMO decel [m/s^2]")
    sigma: float = setting(0.5, ge=0.0, le=1.0, doc="Krauss driver imperfection")
    tau_s: float = setting(1.0, gt=0.0, doc="desired time headway [s]")
    min_gap_m: float = setting(2.5, ge=0.0, doc="standstill gap [m]")
    # SUMO's left-turners waiting inside the junction otherwise deadlock against foes stopped at red
    # (docs/DESIGN_CHOICES.md).
    junction_foe_ignore_prob: float = setting(
        1.0,
        ge=0.0,
        le=1.0,
        doc="SUMO jmIgnoreJunctionFoeProb of left-turning vehicles: inside the junction they clear it",
    )
    through_foe_ignore_prob: float | None = setting(
        None,
        ge=0.0,
        le=1.0,
        doc="jmIgnoreJunctionFoeProb of straight and right-turning vehicles (None: junction_foe_ignore_prob). "
        "At 1.0 they also drive into a vehicle still inside the junction when their light turns green - the "
        "ego clearing the box. At 0.0 the through queues also wait for left-turners in the box: use it "
        "with through_ignores_left_turners (the crossroad does; docs/DESIGN_CHOICES.md)",
    )
    brake_for_ego: bool = setting(
        False,
        doc="SUMO's drivers brake (at decel_mps2) for an ego inside the junction box in their way: ahead within "
        "their stopping distance + tau_s reaction + min_gap_m, inside their path corridor (turning on their "
        "route's curvature in the junction). SUMO itself does this only for an ego on a lane it knows; inside "
        "the junction the ego is often between SUMO's internal lanes, invisible to followers and crossing "
        "traffic, and SUMO's left-turners ignore vehicles in the junction altogether "
        "(junction_foe_ignore_prob)",
    )
    brake_for_ego_path_m: float = setting(
        0.0,
        ge=0.0,
        le=100.0,
        doc="with brake_for_ego, drivers of a crossing phase (never green together with the ego's movement) also "
        "brake for the ego's path ahead inside the junction, up to this far [m] along its route's arc from "
        "where it is, standing or not: it entered on its green and is clearing the junction, and the next "
        "phase waits for it (traffic law). The present-pose rule alone let E-W cars drive up to a left-turning "
        "ego that had stopped in their lanes and stop nose to nose in its way, and both waited for ever. Only "
        "drivers still before the junction that can stop before it are held; one held waits until the ego "
        "has left the junction. 0 = off",
    )
    brake_for_ego_lookahead_s: float = setting(
        0.0,
        ge=0.0,
        le=3.0,
        doc="with brake_for_ego, drivers also brake for where the ego will be (straight on at its speed) up to "
        "this far ahead [s, in 0.5 s steps], their own reach lengthened by their travel meanwhile: a car that "
        "creeps into a lane is seen before it is in it; 0 = the ego's present pose only",
    )
    through_ignores_left_turners: bool = setting(
        False,
        doc="straight and right-turning vehicles ignore SUMO's left-turners at the junction (SUMO "
        "junctionModel.ignoreTypes): with through_foe_ignore_prob 0 they then still wait for the ego and for "
        "each other inside the junction, but not for left-turners waiting in the box",
    )


@dataclass(frozen=True)
class TrafficSpec:
    veh_per_hour_per_lane: float = setting(800.0, ge=0.0, doc="flow of every route, per entry lane [veh/h]")
    route_overrides: dict[str, float] = dataclasses.field(
        default_factory=dict, metadata={"doc": "route code -> flow [veh/h per lane]"}
    )
    arrivals: Literal["regular", "poisson"] = setting(
        "regular",
        doc="departures of each flow: 'regular' = equally spaced (SUMO vehsPerHour), 'poisson' = "
        "exponential headways of the same mean (SUMO period=exp(rate)), as random arrivals are",
    )
    vehicle: VehicleTypeSpec = setting(VehicleTypeSpec())


@dataclass(frozen=True)
class InterestGroupSpec:
    route: str = setting(doc="route code (from-arm code + to-arm code)")
    count: int = setting(ge=0, le=16, doc="number of vehicle slots in the observation")


@dataclass(frozen=True)
class TaskSpec:
    entry_lane: str = setting(doc="lane id '<arm>_in_<i>' the ego starts on")
    exit_lanes: tuple[str, ...] = setting(doc="lane ids '<arm>_out_<i>', one candidate path each")
    control_distance_m: float = setting(gt=0.0, doc="Bezier control point distance e from the box edge [m]")
    interested: tuple[InterestGroupSpec, ...] = setting(doc="interested vehicle groups in observation order")
    yield_to: tuple[str, ...] = setting(
        (),
        doc="straight routes with priority the ego gives way to inside the junction (an unprotected left turn: "
        "the oncoming straight route); see idc_control.right_of_way.yield_wall",
    )


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    geodetic_origin: GeodeticOrigin
    arms: tuple[ArmSpec, ...]
    junction: JunctionSpec
    signals: SignalSpec
    traffic: TrafficSpec
    tasks: dict[str, TaskSpec]


# ------------------------------------------------------------------------------------------- geometry


def unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


@dataclass(frozen=True)
class Lane:
    """A straight lane of an arm with its centreline from ``start`` to ``end`` (in travel direction)."""

    id: str
    arm: str
    index: int
    inbound: bool
    width_m: float
    movements: tuple[str, ...]
    start: np.ndarray  # (2,) map frame [m]
    end: np.ndarray  # (2,) [m]; for inbound lanes: on the stop line; outbound: arm end
    offset_m: float  # signed lateral offset of the centreline from the arm axis (positive = right of inbound)

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    @property
    def heading(self) -> float:
        d = self.direction
        return math.atan2(d[1], d[0])

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right lane edge lines, each (2, 2) = [start, end] [m]."""
        n_left = np.array([-self.direction[1], self.direction[0]])
        half = 0.5 * self.width_m * n_left
        return np.stack([self.start + half, self.end + half]), np.stack([self.start - half, self.end - half])


@dataclass(frozen=True)
class Route:
    """A movement from an entry arm to an exit arm; ``code`` is from-arm code + to-arm code."""

    code: str
    index: int
    from_arm: str
    to_arm: str
    movement: str
    entry_lanes: tuple[str, ...]
    exit_lanes: tuple[str, ...]


@dataclass(frozen=True)
class Scenario:
    """A validated intersection with its derived geometry. Build with :func:`load_scenario`."""

    spec: ScenarioSpec
    source: str

    @property
    def name(self) -> str:
        return self.spec.name

    @cached_property
    def arms(self) -> Mapping[str, ArmSpec]:
        return {a.id: a for a in self.spec.arms}

    @cached_property
    def lanes(self) -> Mapping[str, Lane]:
        lanes: dict[str, Lane] = {}
        for arm in self.spec.arms:
            out_dir = unit(math.radians(arm.direction_deg))
            right_of_in = np.array([-out_dir[1], out_dir[0]])  # right of the inbound direction (-out_dir)
            far = arm.stop_line_m + arm.length_m
            offset = 0.0
            for i, spec in enumerate(arm.lanes_in):
                c = offset + 0.5 * spec.width_m
                offset += spec.width_m
                lanes[f"{arm.id}_in_{i}"] = Lane(
                    f"{arm.id}_in_{i}",
                    arm.id,
                    i,
                    True,
                    spec.width_m,
                    spec.movements,
                    far * out_dir + c * right_of_in,
                    arm.stop_line_m * out_dir + c * right_of_in,
                    c,
                )
            offset = 0.0
            for i, out_spec in enumerate(arm.lanes_out):
                c = offset + 0.5 * out_spec.width_m
                offset += out_spec.width_m
                lanes[f"{arm.id}_out_{i}"] = Lane(
                    f"{arm.id}_out_{i}",
                    arm.id,
                    i,
                    False,
                    out_spec.width_m,
                    (),
                    arm.stop_line_m * out_dir - c * right_of_in,
                    far * out_dir - c * right_of_in,
                    -c,
                )
        return lanes

    def target_arm(self, arm_id: str, movement: str) -> str | None:
        """The arm reached from ``arm_id`` by ``movement`` (classified by turning angle), or None."""
        arm = self.arms[arm_id]
        heading_in = math.radians(arm.direction_deg) + math.pi
        best, best_err = None, math.radians(45.0)
        wanted = {"left": math.pi / 2, "straight": 0.0, "right": -math.pi / 2}[movement]
        for other in self.spec.arms:
            if other.id == arm_id:
                continue
            turn = wrap_angle(math.radians(other.direction_deg) - heading_in)
            err = abs(wrap_angle(turn - wanted))
            if err < best_err:
                best, best_err = other.id, err
        return best

    @cached_property
    def routes(self) -> Mapping[str, Route]:
        routes: dict[str, Route] = {}
        for arm in self.spec.arms:
            for movement in ("left", "straight", "right"):
                entry = tuple(f"{arm.id}_in_{i}" for i, ln in enumerate(arm.lanes_in) if movement in ln.movements)
                if not entry:
                    continue
                to = self.target_arm(arm.id, movement)
                assert to is not None  # checked by validation
                code = arm.code + self.arms[to].code
                exits = tuple(f"{to}_out_{i}" for i in range(len(self.arms[to].lanes_out)))
                routes[code] = Route(code, len(routes), arm.id, to, movement, entry, exits)
        return routes

    def route_of_lanes(self, entry_lane: str, exit_lane: str) -> Route:
        for r in self.routes.values():
            if entry_lane in r.entry_lanes and exit_lane in r.exit_lanes:
                return r
        raise KeyError(f"no route from {entry_lane} to {exit_lane}")

    def task(self, name: str) -> TaskSpec:
        try:
            return self.spec.tasks[name]
        except KeyError:
            raise KeyError(f"{self.source}: unknown task {name!r}; expected one of {sorted(self.spec.tasks)}") from None

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(self.spec.tasks)

    def task_route(self, name: str) -> Route:
        t = self.task(name)
        return self.route_of_lanes(t.entry_lane, t.exit_lanes[0])

    def signal_group_of(self, arm_id: str, movement: str) -> str:
        key = f"{arm_id}.{movement}"
        for g in self.spec.signals.groups:
            if key in g.movements:
                return g.id
        raise KeyError(key)

    def crossing_phases(self, group_a: str, group_b: str) -> bool:
        """Whether signal groups ``group_a`` and ``group_b`` are never green in the same phase of the plan: their
        movements cross, and a vehicle of one still inside the junction when the other turns green is clearing it
        (the other's drivers wait for it)."""
        return not any(
            p.states.get(group_a) == "green" and p.states.get(group_b) == "green" for p in self.spec.signals.plan
        )

    def signal_state(self, time_s: float) -> dict[str, str]:
        """State of every signal group at simulation time ``time_s`` [s] (plan cycled from ``offset_s``)."""
        plan = self.spec.signals.plan
        cycle = sum(p.duration_s for p in plan)
        t = (time_s + self.spec.signals.offset_s) % cycle
        for phase in plan:
            if t < phase.duration_s:
                return dict(phase.states)
            t -= phase.duration_s
        return dict(plan[-1].states)

    @property
    def cycle_s(self) -> float:
        return sum(p.duration_s for p in self.spec.signals.plan)

    def turn_radius_m(self, route_code: str) -> float:
        """Radius of the arc a vehicle of ``route_code`` follows inside the junction [m] (inf if straight).

        The arc pivots about the junction corner on the turning side, where the entry arm's stop line
        meets the exit arm's; the radius is that corner's distance from the entry lane centre on the stop
        line. On the paper's crossroad this gives Table II: 25 + 1.875 = 26.875 m left, 25 - 9.375 =
        15.625 m right.
        """
        r = self.routes[route_code]
        if r.movement == "straight":
            return math.inf
        entry = [self.lanes[i] for i in r.entry_lanes]
        p_in = np.mean([ln.end for ln in entry], axis=0)
        d_in = entry[0].direction
        exit_lane = self.lanes[r.exit_lanes[0]]
        d_out = exit_lane.direction
        # Entry stop line: p_in + s * n_in; exit line: exit start + t * n_out (n = normals of travel).
        n_in = np.array([-d_in[1], d_in[0]])
        n_out = np.array([-d_out[1], d_out[0]])
        st = np.linalg.solve(np.array([n_in, -n_out]).T, exit_lane.start - p_in)
        return float(abs(st[0]))

    @cached_property
    def geometry_hash(self) -> str:
        """SHA-256 (16 hex) over the geometry and all task definitions (the SUMO files' cache key)."""
        geometry, tasks = self._hash_parts
        return _sha16({**geometry, "tasks": tasks})

    def task_geometry_hash(self, task: str, interested: list[dict] | None = None) -> str:
        """SHA-256 (16 hex) over the geometry and the definition of ``task`` alone: what a task's checkpoint must
        match, so that changing one task leaves the others' models valid. ``interested`` (a list of
        ``{"route", "count"}``) hashes the task as if it watched those groups instead of its own: how a checkpoint
        trained before the task gained a watched route is told apart from one of another geometry."""
        self.task(task)  # a clear error for an unknown task
        geometry, tasks = self._hash_parts
        definition = tasks[task] if interested is None else {**tasks[task], "interested": list(interested)}
        return _sha16({**geometry, "task": definition})

    @cached_property
    def _hash_parts(self) -> tuple[dict, dict]:
        """(arms and junction, task name -> definition) as the hashes see them: without ``yield_to``, a traffic
        rule like the signal plan (checked separately)."""
        m = to_mapping(self.spec)
        tasks = {name: {k: v for k, v in t.items() if k != "yield_to"} for name, t in m["tasks"].items()}
        return {"arms": m["arms"], "junction": m["junction"]}, tasks

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        """Boolean mask of points (..., 2) inside the junction box."""
        jx, jy = self.spec.junction.x_range_m, self.spec.junction.y_range_m
        return (xy[..., 0] >= jx[0]) & (xy[..., 0] <= jx[1]) & (xy[..., 1] >= jy[0]) & (xy[..., 1] <= jy[1])


def _sha16(payload: dict) -> str:
    """The first 16 hex digits of the SHA-256 of ``payload`` as sorted JSON."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def wrap_angle(a):
    """Wrap angles [rad] to (-pi, pi]; works on floats, numpy arrays and torch tensors."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


# ----------------------------------------------------------------------------------------- validation


def _validate(spec: ScenarioSpec, source: str) -> Scenario:
    def fail(key: str, msg: str) -> NoReturn:
        raise ScenarioError(source, key, msg)

    ids = [a.id for a in spec.arms]
    codes = [a.code for a in spec.arms]
    if len(spec.arms) < 3:
        fail("arms", f"expected at least 3 arms, got {len(spec.arms)}")
    if len(set(ids)) != len(ids):
        fail("arms", f"arm ids must be unique, got {ids}")
    if len(set(codes)) != len(codes) or any(len(c) != 1 for c in codes):
        fail("arms", f"arm codes must be unique single letters, got {codes}")
    for i, arm in enumerate(spec.arms):
        if not arm.lanes_in and not arm.lanes_out:
            fail(f"arms[{i}]", "an arm needs at least one lane")
    jx, jy = spec.junction.x_range_m, spec.junction.y_range_m
    if not (jx[0] < 0 < jx[1] and jy[0] < 0 < jy[1]):
        fail("junction", "the junction box must contain the origin (the junction centre)")

    scenario = Scenario(spec, source)
    for i, arm in enumerate(spec.arms):
        for j, lane in enumerate(arm.lanes_in):
            if not lane.movements:
                fail(f"arms[{i}].lanes_in[{j}].movements", "expected at least one movement")
            for m in lane.movements:
                to = scenario.target_arm(arm.id, m)
                if to is None:
                    fail(f"arms[{i}].lanes_in[{j}].movements", f"lane leads nowhere: no arm lies {m} of {arm.id}")
                if not scenario.arms[to].lanes_out:
                    fail(f"arms[{i}].lanes_in[{j}].movements", f"lane leads nowhere: arm {to} has no outbound lane")

    group_ids = [g.id for g in spec.signals.groups]
    if len(set(group_ids)) != len(group_ids):
        fail("signals.groups", f"group ids must be unique, got {group_ids}")
    controlled: dict[str, str] = {}
    for gi, g in enumerate(spec.signals.groups):
        for gm in g.movements:
            arm_id, _, movement = gm.partition(".")
            if arm_id not in scenario.arms or movement not in ("left", "straight", "right"):
                fail(f"signals.groups[{gi}].movements", f"expected '<arm>.<left|straight|right>', got {gm!r}")
            if gm in controlled:
                fail(f"signals.groups[{gi}].movements", f"{gm} is already in group {controlled[gm]}")
            controlled[gm] = g.id
    for arm in spec.arms:
        for lane in arm.lanes_in:
            for m in lane.movements:
                if f"{arm.id}.{m}" not in controlled:
                    fail("signals.groups", f"movement {arm.id}.{m} belongs to no signal group")
    if not spec.signals.plan:
        fail("signals.plan", "expected at least one phase")
    for pi_, phase in enumerate(spec.signals.plan):
        missing = set(group_ids) - set(phase.states)
        extra = set(phase.states) - set(group_ids)
        if missing or extra:
            fail(f"signals.plan[{pi_}].states", f"expected a state for exactly {group_ids}")

    for code in spec.traffic.route_overrides:
        if code not in scenario.routes:
            fail(f"traffic.route_overrides.{code}", f"unknown route; expected one of {sorted(scenario.routes)}")

    if not spec.tasks:
        fail("tasks", "expected at least one task")
    for name, task in spec.tasks.items():
        key = f"tasks.{name}"
        entry = scenario.lanes.get(task.entry_lane)
        if entry is None or not entry.inbound:
            inbound = sorted(k for k, v in scenario.lanes.items() if v.inbound)
            fail(f"{key}.entry_lane", f"unknown inbound lane {task.entry_lane!r}; expected one of {inbound}")
        if not task.exit_lanes:
            fail(f"{key}.exit_lanes", "expected at least one exit lane")
        for ex in task.exit_lanes:
            out = scenario.lanes.get(ex)
            if out is None or out.inbound:
                outbound = sorted(k for k, v in scenario.lanes.items() if not v.inbound)
                fail(f"{key}.exit_lanes", f"unknown outbound lane {ex!r}; expected one of {outbound}")
            try:
                scenario.route_of_lanes(task.entry_lane, ex)
            except KeyError:
                fail(f"{key}.exit_lanes", f"{ex} is not reachable from {task.entry_lane} by its movements")
        seen_routes = [g.route for g in task.interested]
        if len(set(seen_routes)) != len(seen_routes):
            fail(f"{key}.interested", f"each route may appear once, got {seen_routes}")
        for gi, grp in enumerate(task.interested):
            if grp.route not in scenario.routes:
                fail(
                    f"{key}.interested[{gi}].route",
                    f"unknown route {grp.route!r}; expected one of {sorted(scenario.routes)}",
                )
        for yi, code in enumerate(task.yield_to):
            r = scenario.routes.get(code)
            if r is None or r.movement != "straight":
                straight = sorted(c for c, v in scenario.routes.items() if v.movement == "straight")
                fail(f"{key}.yield_to[{yi}]", f"expected a straight route, one of {straight}; got {code!r}")
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario YAML file.

    Raises:
        SettingsError / ScenarioError: naming the file, the dotted key and what was expected.
    """
    path = Path(path)
    data = load_yaml(path)
    spec = from_mapping(ScenarioSpec, data, source=str(path))
    return _validate(spec, str(path))


def scenario_from_mapping(data: Mapping, source: str = "<mapping>") -> Scenario:
    """Build a scenario from an already parsed mapping (tests, generated scenarios)."""
    return _validate(from_mapping(ScenarioSpec, data, source=source), source)
