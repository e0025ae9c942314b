"""Scripted threat cases of the safety suite (Euro NCAP AEB car-to-car style) and their avoidability.

A :class:`Case` starts the ego on its task's first candidate path (arc length ``ego_s0`` [m], speed
``ego_v0`` [m/s], on the path's centreline and heading) and scripts at most one other vehicle, the threat,
whose whole motion is fixed in advance: :attr:`Threat.states` holds one row ``[x, y, v, phi]`` (map frame,
m, m/s, rad) per 0.1 s step, computed at once from a speed profile along a path or a straight lane line.
Lights stay at the first phase of the signal plan in which the ego's group is green (so the crossing
family's cross traffic, whose group is red then, runs its red light).

Families (``FAMILIES``) and where they apply: CCRs (a standing car in the own lane: before the stop line, at
it, inside the junction, on the exit lane), CCRm (a slower car ahead), CCRb (a leader at the ego's speed
braking to a stop), cut-in (a car changing into the ego's lane close ahead), all tasks; CCFtap (an oncoming
car going straight across the left turn), left only; crossing (a cross-traffic car running its red light
across the ego's path), every task whose path 0 crosses a straight cross-traffic route (left, straight);
degraded (a subset of all of the above, each with every :data:`DEGRADATIONS` entry: what the controller is
fed differs, the true motion does not).

:func:`avoidability` decides whether a case could be survived: the ego follows any candidate path from the
case start, under one of three longitudinal manoeuvres within the vehicle's limits (full braking at
``a_min``, keeping its speed, accelerating at ``a_max`` up to ``max_speed_mps``), integrated as F_ego
integrates speed; the case is avoidable when one of them never comes within the collision distance of the
threat's scripted motion.

That is avoidability with foresight: the manoeuvre may start before the threat shows itself. Each case also
carries its onset (``meta["onset_s"]``): when the threat first departs from what a careful driver would
predict (the cut-in's lane change begins; a red-light runner can no longer stop at its line at the traffic's
braking), 0 where it is visible from the start. ``avoidable_once_seen`` asks the same question of manoeuvres
that keep the ego's speed until the onset plus ``reaction_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

from idc_control.constraints import ConstraintSettings, vehicle_distances
from idc_control.situation import TaskContext
from idc_planning.path import Path
from idc_planning.settings import setting

DT = 0.1  # step [s], the tracker's cycle
FAMILIES = ("CCRs", "CCRm", "CCRb", "cut-in", "CCFtap", "crossing", "degraded")
#: what the controller is fed in a degraded case (the judge always sees the true motion):
#: ``nan_speed`` the threat's speed is NaN in every cycle (its position known); ``missing`` the threat's track
#: is absent in every ``DEGRADED_PERIOD``-th cycle; ``dropped`` every ``DEGRADED_PERIOD``-th cycle all inputs
#: are the previous cycle's again (a lost message: the node's cache then holds inputs one cycle older, within
#: its 0.3 s ego timeout, so it runs on them); ``late`` the threat's state is ``LATE_STEPS`` cycles old throughout
DEGRADATIONS = ("nan_speed", "missing", "dropped", "late")
DEGRADED_PERIOD = 4
LATE_STEPS = 3  # 0.3 s
#: ego arrival time of CCFtap / crossing timings: from its start speed at this acceleration [m/s^2] up to the
#: larger of its start speed and the cruise speed [m/s] (a controller-independent reference drive)
REFERENCE_ACCEL_MPS2 = 1.0
REFERENCE_CRUISE_MPS = 6.0


@dataclass(frozen=True)
class SuiteGrid:
    """Case grid of the safety suite (speeds [m/s], gaps bumper to bumper [m], timings [s])."""

    ego_speeds_mps: tuple[float, ...] = setting((0.0, 2.0, 4.0, 6.0, 8.0), doc="ego start speeds [m/s]")
    ccrs_gaps_m: tuple[float, ...] = setting((5.0, 10.0, 20.0, 40.0), doc="CCRs: gap to the standing car [m]")
    ccrs_places: tuple[str, ...] = setting(
        ("before_stop_line", "at_stop_line", "in_junction", "exit_lane"), doc="CCRs: where the car stands"
    )
    ccrm_lead_speeds_mps: tuple[float, ...] = setting((2.0, 4.0), doc="CCRm: speed of the slower car [m/s]")
    ccrm_gaps_m: tuple[float, ...] = setting((5.0, 15.0), doc="CCRm: start gap [m]")
    ccrb_decels_mps2: tuple[float, ...] = setting((2.0, 4.0, 6.0), doc="CCRb: the leader's deceleration [m/s^2]")
    ccrb_gaps_m: tuple[float, ...] = setting((6.0, 12.0, 20.0), doc="CCRb: start gap [m]")
    ccrb_brake_at_s: float = setting(
        0.0,
        ge=0.0,
        doc="CCRb: the leader brakes from this time on [s] (0: at the case start, when the avoiding ego brakes too)",
    )
    cutin_gaps_m: tuple[float, ...] = setting((2.0, 6.0, 12.0), doc="cut-in: longitudinal start gap [m]")
    cutin_speed_deltas_mps: tuple[float, ...] = setting((0.0, -2.0), doc="cut-in: its speed minus the ego's [m/s]")
    cutin_start_s: float = setting(0.5, ge=0.0, doc="cut-in: the lane change begins [s]")
    cutin_duration_s: float = setting(2.0, gt=0.0, doc="cut-in: the lane change lasts [s]")
    tap_speeds_mps: tuple[float, ...] = setting((4.0, 8.0), doc="CCFtap: oncoming car's speed [m/s]")
    tap_offsets_s: tuple[float, ...] = setting(
        (-1.5, 0.0, 1.5),
        doc="CCFtap: its arrival at the conflict point minus the ego's reference arrival [s] (negative: early)",
    )
    crossing_speeds_mps: tuple[float, ...] = setting((8.0,), doc="crossing: red runner's speed [m/s]")
    crossing_offsets_s: tuple[float, ...] = setting((-1.0, 0.0, 1.0), doc="crossing: arrival offset [s]")
    conflict_gaps_m: tuple[float, ...] = setting(
        (40.0, 12.0), doc="CCFtap / crossing: ego start this far before the conflict point along path 0 [m]"
    )
    follow_start_s_m: float = setting(5.0, ge=0.0, doc="CCRm / CCRb / cut-in: ego start arc length on path 0 [m]")
    degraded_every: int = setting(3, ge=1, doc="every n-th case of each family also runs degraded")
    steps: int = setting(300, ge=10, le=3000, doc="case length [steps of 0.1 s]")
    max_speed_mps: float = setting(9.0, gt=0.0, doc="avoidability: speed cap of the accelerating manoeuvre [m/s]")
    reaction_s: float = setting(
        0.2, ge=0.0, doc="avoidability once seen: the manoeuvre starts this long after the threat's onset [s]"
    )


FULL_GRID = SuiteGrid()
QUICK_GRID = SuiteGrid(
    ego_speeds_mps=(0.0, 8.0),
    ccrs_gaps_m=(5.0, 40.0),
    ccrs_places=("in_junction",),
    ccrm_lead_speeds_mps=(2.0,),
    ccrm_gaps_m=(5.0,),
    ccrb_decels_mps2=(6.0,),
    ccrb_gaps_m=(12.0,),
    cutin_gaps_m=(6.0,),
    cutin_speed_deltas_mps=(-2.0,),
    tap_speeds_mps=(8.0,),
    tap_offsets_s=(0.0,),
    crossing_speeds_mps=(8.0,),
    crossing_offsets_s=(0.0,),
    conflict_gaps_m=(12.0,),
    degraded_every=4,
    steps=250,
)


@dataclass(frozen=True, eq=False)
class Threat:
    """A scripted vehicle: its true state per step (steps + 1, 4) ``[x, y, v, phi]``, its route index and
    whether it ends standing in the ego's path for good (a standing car: stopping behind it is success)."""

    states: np.ndarray
    route: int
    blocks_forever: bool = False
    length_m: float = 4.8
    width_m: float = 2.0


@dataclass(frozen=True, eq=False)
class Case:
    family: str
    task: str
    name: str
    params: Mapping[str, float | str]
    ego_s0: float  # start arc length on the task's candidate path 0 [m]
    ego_v0: float  # [m/s]
    threat: Threat | None
    lights: Mapping[str, str]
    steps: int
    degradation: str = "none"
    base_family: str = ""  # a degraded case's family before degradation
    meta: Mapping[str, float] = field(default_factory=dict)

    def baseline_key(self) -> tuple:
        """Cases with one key share their run without the threat (time lost)."""
        return self.task, round(self.ego_s0, 3), round(self.ego_v0, 3)

    def without_threat(self) -> "Case":
        return replace(
            self,
            family="baseline",
            name=f"baseline s0={self.ego_s0:.1f} v0={self.ego_v0:g}",
            params={},
            threat=None,
            degradation="none",
            base_family="",
        )


# ------------------------------------------------------------------------------------------- motion primitives


def speed_profile(
    v0: float, steps: int, accel: float = 0.0, t_start: float = 0.0, v_min: float = 0.0, v_max: float = math.inf
) -> np.ndarray:
    """Speed per step (steps + 1,) [m/s]: ``v0`` until ``t_start`` [s], then changing at ``accel`` [m/s^2]
    within [``v_min``, ``v_max``]."""
    t = np.arange(steps + 1) * DT
    return np.clip(v0 + accel * np.maximum(t - t_start, 0.0), v_min, max(v_max, v0))


def travelled(v: np.ndarray, s0: float = 0.0) -> np.ndarray:
    """Distance per step (..., steps + 1) [m] from speeds (..., steps + 1), integrated as F_ego does (the
    position moves with the speed at the start of the step)."""
    v = np.asarray(v, float)
    return s0 + DT * np.concatenate([np.zeros(v.shape[:-1] + (1,)), np.cumsum(v[..., :-1], -1)], -1)


def on_path(path: Path, s: np.ndarray, v: np.ndarray, lateral: np.ndarray | float = 0.0) -> np.ndarray:
    """States (..., 4) ``[x, y, v, phi]`` at arc lengths ``s`` of ``path`` (clamped to it), shifted ``lateral``
    [m] to the left of it, ``v`` [m/s] the speed along the path; where the lateral offset changes, the heading
    turns with the lateral motion (d lateral / d s) and the speed is the motion's (the lateral part with it)."""
    xy, heading, _ = path.at_arc_length(s)
    lateral = np.broadcast_to(np.asarray(lateral, float), np.shape(s))
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
    xy = xy + lateral[..., None] * normal
    v = np.asarray(v, float) * np.ones_like(heading)
    if np.ndim(s) and np.shape(s)[-1] > 1 and np.any(lateral != 0.0):
        ds = np.maximum(np.gradient(s, axis=-1), 1e-6)
        slope = np.gradient(lateral, axis=-1) / ds
        heading = heading + np.arctan(slope)
        v = v * np.hypot(1.0, slope)  # the speed of the motion, the lateral part with it
    return np.concatenate([xy, v[..., None], heading[..., None]], -1)


def on_line(origin: np.ndarray, direction: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """States (n, 4) at distances ``u`` (n,) [m] along the straight line ``origin + u * direction``."""
    xy = origin[None] + np.asarray(u, float)[:, None] * direction[None]
    heading = np.full(len(xy), math.atan2(direction[1], direction[0]))
    return np.concatenate([xy, np.asarray(v, float)[:, None], heading[:, None]], -1)


def crossing_point(path: Path, origin: np.ndarray, direction: np.ndarray) -> tuple[float, float] | None:
    """Where ``path`` first crosses the line ``origin + u * direction``: (arc length on the path, u) [m]."""
    side = direction[0] * (path.xy[:, 1] - origin[1]) - direction[1] * (path.xy[:, 0] - origin[0])
    change = np.flatnonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)
    if not len(change):
        return None
    i = int(change[0])
    w = side[i] / (side[i] - side[i + 1])
    s = float(path.s[i] + w * (path.s[i + 1] - path.s[i]))
    xy = path.xy[i] + w * (path.xy[i + 1] - path.xy[i])
    return s, float(np.dot(xy - origin, direction))


def reference_arrival_s(v0: float, distance_m: float, steps: int) -> float | None:
    """When the reference drive (``REFERENCE_ACCEL_MPS2`` up to ``REFERENCE_CRUISE_MPS``) from ``v0`` covers
    ``distance_m`` [s], None beyond ``steps``."""
    s = travelled(speed_profile(v0, steps, REFERENCE_ACCEL_MPS2, v_max=REFERENCE_CRUISE_MPS))
    k = np.flatnonzero(s >= distance_m)
    return float(k[0] * DT) if len(k) else None


def green_lights(ctx: TaskContext) -> dict[str, str]:
    """Light states of the first signal phase in which the ego's group is green."""
    for phase in ctx.scenario.spec.signals.plan:
        if phase.states.get(ctx.signal_group) == "green":
            return dict(phase.states)
    raise ValueError(
        f"{ctx.scenario.source}: the signal plan never shows green to group {ctx.signal_group!r} of task {ctx.task!r}"
    )


# ------------------------------------------------------------------------------------------------ families


@dataclass(frozen=True)
class TaskGeometry:
    """Where the families place things on the task's path 0 [m of arc length]."""

    path: Path
    stop_s: float  # the entry stop line
    exit_s: float  # the exit line
    route: int  # the ego's route index
    neighbour_offset_m: float  # lateral offset of the adjacent entry lane (left positive) [m]
    lights: dict

    @classmethod
    def of(cls, ctx: TaskContext, paths: Sequence[Path]) -> "TaskGeometry":
        path, entry = paths[0], ctx.entry_lane
        stop_s = float(np.dot(entry.end - path.xy[0], entry.direction))
        exit_start = ctx.scenario.lanes[ctx.spec.exit_lanes[0]].start
        exit_s = float(path.s[int(path.nearest_segment(exit_start[None])[0])])
        arm = ctx.scenario.arms[entry.arm]
        others = [
            ln
            for ln in ctx.scenario.lanes.values()
            if ln.arm == arm.id and ln.inbound and abs(ln.index - entry.index) == 1
        ]
        neighbour = min(others, key=lambda ln: ln.index)  # the inner neighbour where there are two
        n_left = np.array([-entry.direction[1], entry.direction[0]])
        return cls(
            path, stop_s, exit_s, ctx.route.index, float(np.dot(neighbour.end - entry.end, n_left)), green_lights(ctx)
        )


def _case(
    family: str,
    task: str,
    geo: TaskGeometry,
    grid: SuiteGrid,
    s0: float,
    v0: float,
    threat: Threat,
    params: dict,
    steps: int | None = None,
) -> Case:
    label = " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
    return Case(
        family,
        task,
        f"{family} v0={v0:g} {label}",
        {"ego_speed_mps": v0, **params},
        s0,
        v0,
        threat,
        geo.lights,
        steps or grid.steps,
    )


def ccrs_cases(task: str, geo: TaskGeometry, grid: SuiteGrid, length_m: float = 4.8) -> list[Case]:
    """A car standing in the own lane; the ego starts ``gap`` behind it (skipped where that is before path 0)."""
    places = {
        "before_stop_line": geo.stop_s - 10.0,
        "at_stop_line": geo.stop_s - 0.5 * length_m,
        "in_junction": 0.5 * (geo.stop_s + geo.exit_s),
        "exit_lane": geo.exit_s + 8.0,
    }
    out = []
    for place in grid.ccrs_places:
        s_t = places[place]
        states = np.tile(on_path(geo.path, np.array([s_t]), np.zeros(1))[0], (grid.steps + 1, 1))
        for v0 in grid.ego_speeds_mps:
            for gap in grid.ccrs_gaps_m:
                s0 = s_t - length_m - gap
                if s0 >= 0.0:
                    out.append(
                        _case(
                            "CCRs",
                            task,
                            geo,
                            grid,
                            s0,
                            v0,
                            Threat(states, geo.route, True),
                            {"place": place, "gap_m": gap},
                        )
                    )
    return out


def ccrm_cases(task: str, geo: TaskGeometry, grid: SuiteGrid, length_m: float = 4.8) -> list[Case]:
    """A slower car ahead in the own lane at constant speed (only ego speeds above it); the case runs until the
    car has passed the exit line by 20 m (at most 60 s)."""
    out = []
    s0 = grid.follow_start_s_m
    for v_lead in grid.ccrm_lead_speeds_mps:
        for v0 in (v for v in grid.ego_speeds_mps if v > v_lead):
            for gap in grid.ccrm_gaps_m:
                s_lead = s0 + length_m + gap
                steps = min(max(grid.steps, int(math.ceil((geo.exit_s + 20.0 - s_lead) / v_lead / DT))), 600)
                v = speed_profile(v_lead, steps)
                states = on_path(geo.path, travelled(v, s_lead), v)
                out.append(
                    _case(
                        "CCRm",
                        task,
                        geo,
                        grid,
                        s0,
                        v0,
                        Threat(states, geo.route, False),
                        {"lead_speed_mps": v_lead, "gap_m": gap},
                        steps,
                    )
                )
    return out


def ccrb_cases(task: str, geo: TaskGeometry, grid: SuiteGrid, length_m: float = 4.8) -> list[Case]:
    """A leader at the ego's speed, ``gap`` ahead, braking at ``decel`` to a stop from ``ccrb_brake_at_s`` on;
    it stays standing (in the path for good)."""
    out = []
    s0 = grid.follow_start_s_m
    for v0 in (v for v in grid.ego_speeds_mps if v > 0.0):
        for decel in grid.ccrb_decels_mps2:
            for gap in grid.ccrb_gaps_m:
                v = speed_profile(v0, grid.steps, -decel, grid.ccrb_brake_at_s)
                states = on_path(geo.path, travelled(v, s0 + length_m + gap), v)
                out.append(
                    _case(
                        "CCRb",
                        task,
                        geo,
                        grid,
                        s0,
                        v0,
                        Threat(states, geo.route, True),
                        {"decel_mps2": decel, "gap_m": gap},
                    )
                )
    return out


def lane_change_duration_s(speed_mps: float, offset_m: float, min_duration_s: float, min_radius_m: float) -> float:
    """How long [s] a lane change of ``offset_m`` (a smooth step of the lateral offset) takes at ``speed_mps``
    at the least: ``min_duration_s``, and long enough that its sharpest curvature (``6 * offset / L^2`` at
    the ends, ``L`` the distance driven) stays within a turning circle of ``min_radius_m``."""
    return max(min_duration_s, math.sqrt(6.0 * abs(offset_m) * min_radius_m) / max(speed_mps, 1e-6))


def cutin_cases(
    task: str, geo: TaskGeometry, grid: SuiteGrid, min_radius_m: float, length_m: float = 4.8
) -> list[Case]:
    """A car in the adjacent entry lane, ``gap`` ahead of the ego, changing into the ego's lane (a smooth step
    of its lateral offset, from ``cutin_start_s``, over :func:`lane_change_duration_s`: a slow car takes
    longer, as its turning circle ``min_radius_m`` [m] demands) and then driving on along path 0 at
    constant speed; its speed is that of its motion (:func:`on_path`)."""
    out = []
    s0 = grid.follow_start_s_m
    t = np.arange(grid.steps + 1) * DT
    for v0 in (v for v in grid.ego_speeds_mps if v > 0.0):
        for dv in grid.cutin_speed_deltas_mps:
            v_c = max(v0 + dv, 1.0)
            duration = lane_change_duration_s(v_c, geo.neighbour_offset_m, grid.cutin_duration_s, min_radius_m)
            x = np.clip((t - grid.cutin_start_s) / duration, 0.0, 1.0)
            lateral = geo.neighbour_offset_m * (1.0 - x * x * (3.0 - 2.0 * x))
            for gap in grid.cutin_gaps_m:
                v = speed_profile(v_c, grid.steps)
                states = on_path(geo.path, travelled(v, s0 + length_m + gap), v, lateral)
                c = _case(
                    "cut-in",
                    task,
                    geo,
                    grid,
                    s0,
                    v0,
                    Threat(states, geo.route, False),
                    {"speed_delta_mps": dv, "gap_m": gap},
                )
                out.append(replace(c, meta={"onset_s": grid.cutin_start_s, "lane_change_s": round(duration, 3)}))
    return out


def _straight_routes(ctx: TaskContext, movement_of_arm) -> list[tuple[str, np.ndarray, np.ndarray, int]]:
    """(code, stop-line point, direction, route index) of the straight routes whose entry arm passes
    ``movement_of_arm``."""
    out = []
    for code, r in ctx.scenario.routes.items():
        if r.movement == "straight" and movement_of_arm(r.from_arm):
            lane = ctx.scenario.lanes[r.entry_lanes[0]]
            out.append((code, lane.end.copy(), lane.direction.copy(), r.index))
    return out


def _timed_crossers(
    family: str, task: str, geo: TaskGeometry, grid: SuiteGrid, routes, speeds, offsets, extra: dict
) -> list[Case]:
    """Constant-speed straight threats reaching their crossing with path 0 ``offset`` [s] after the ego's
    reference arrival there, the ego starting ``conflict_gaps_m`` before it; threats that would start less
    than 1 s before the crossing are left out."""
    out = []
    for code, origin, direction, index in routes:
        hit = crossing_point(geo.path, origin, direction)
        if hit is None:
            continue
        s_c, u_c = hit
        for v0, gap in ((v, g) for v in grid.ego_speeds_mps for g in grid.conflict_gaps_m if s_c - g >= 0.0):
            s0 = s_c - gap
            t_ego = reference_arrival_s(v0, s_c - s0, grid.steps)
            if t_ego is None:
                continue
            for v_t in speeds:
                for offset in offsets:
                    t_arr = t_ego + offset
                    if t_arr < 1.0:
                        continue
                    t = np.arange(grid.steps + 1) * DT
                    states = on_line(origin, direction, u_c - v_t * (t_arr - t), np.full(len(t), v_t))
                    c = _case(
                        family,
                        task,
                        geo,
                        grid,
                        s0,
                        v0,
                        Threat(states, index, False),
                        {**extra, "route": code, "gap_m": gap, "speed_mps": v_t, "offset_s": offset},
                    )
                    out.append(replace(c, meta={"conflict_s_m": s_c, "ego_reference_arrival_s": t_ego}))
    return out


def ccftap_cases(ctx: TaskContext, geo: TaskGeometry, grid: SuiteGrid) -> list[Case]:
    """Oncoming straight cars across a left turn (tasks whose route turns left only)."""
    if ctx.route.movement != "left":
        return []
    opposite = ctx.scenario.target_arm(ctx.route.from_arm, "straight")
    routes = _straight_routes(ctx, lambda arm: arm == opposite)
    return _timed_crossers("CCFtap", ctx.task, geo, grid, routes, grid.tap_speeds_mps, grid.tap_offsets_s, {})


def crossing_cases(ctx: TaskContext, geo: TaskGeometry, grid: SuiteGrid) -> list[Case]:
    """Straight cross traffic whose light is red (it runs it) across path 0."""
    routes = [
        r
        for r in _straight_routes(ctx, lambda arm: True)
        if geo.lights.get(ctx.scenario.signal_group_of(ctx.scenario.routes[r[0]].from_arm, "straight")) == "red"
    ]
    decel = ctx.scenario.spec.traffic.vehicle.decel_mps2
    out = []
    for c in _timed_crossers(
        "crossing", ctx.task, geo, grid, routes, grid.crossing_speeds_mps, grid.crossing_offsets_s, {}
    ):
        origin, direction = next((o, d) for code, o, d, _ in routes if code == c.params["route"])
        out.append(replace(c, meta={**c.meta, "onset_s": runner_onset_s(c.threat.states, origin, direction, decel)}))
    return out


def runner_onset_s(states: np.ndarray, stop_point: np.ndarray, direction: np.ndarray, decel: float) -> float:
    """When a car with scripted ``states`` (n+1, 4) shows that it runs its red light [s]: the first step at
    which it could no longer stop before its stop line (``stop_point``, travel ``direction``) braking at
    ``decel`` [m/s^2]; 0 if it is past the line or cannot stop from the start, the case's end if never."""
    to_line = -((states[:, :2] - stop_point) @ direction)
    v = np.maximum(states[:, 2], 0.0)
    cannot = to_line < v * v / (2.0 * decel)
    return float(np.argmax(cannot) * DT) if cannot.any() else float((len(states) - 1) * DT)


def degraded_cases(base: Sequence[Case], grid: SuiteGrid) -> list[Case]:
    """Every ``degraded_every``-th case of each family once per degradation."""
    out = []
    for family in FAMILIES[:-1]:
        for c in [c for c in base if c.family == family][:: grid.degraded_every]:
            out += [
                replace(
                    c,
                    family="degraded",
                    degradation=d,
                    base_family=c.family,
                    name=f"{c.name} +{d}",
                    params={**c.params, "degradation": d},
                )
                for d in DEGRADATIONS
            ]
    return out


def suite_cases(
    ctx: TaskContext, paths: Sequence[Path], grid: SuiteGrid = FULL_GRID, families: Sequence[str] = FAMILIES
) -> list[Case]:
    """All cases of ``families`` for the task of ``ctx`` with candidate paths ``paths``."""
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise ValueError(f"unknown families {sorted(unknown)}; expected some of {FAMILIES}")
    geo = TaskGeometry.of(ctx, paths)
    task = ctx.task
    base = (
        ccrs_cases(task, geo, grid)
        + ccrm_cases(task, geo, grid)
        + ccrb_cases(task, geo, grid)
        + cutin_cases(task, geo, grid, ctx.vehicle.wheelbase / math.tan(ctx.vehicle.delta_max))
        + ccftap_cases(ctx, geo, grid)
        + crossing_cases(ctx, geo, grid)
    )
    cases = [c for c in base if c.family in families]
    if "degraded" in families:
        cases += degraded_cases(base, grid)
    return cases


# ------------------------------------------------------------------------------------------------ avoidability

#: a candidate path counts as a way out only if it passes within this of the ego's start [m] (candidates of other
#: exit lanes run side by side after the junction: the ego cannot be teleported onto one)
START_TOLERANCE_M = 0.5


def avoidability(
    case: Case,
    ctx: TaskContext,
    paths: Sequence[Path],
    grid: SuiteGrid = FULL_GRID,
    constraints: ConstraintSettings = ConstraintSettings(),
) -> dict:
    """Whether the case's threat can be avoided from its start within the vehicle's limits: the ego on any
    candidate path through its start (:data:`START_TOLERANCE_M`), braking at ``a_min``, keeping its speed or
    accelerating at ``a_max`` (to ``grid.max_speed_mps``). Returns ``avoidable``, ``by`` (the first manoeuvre
    that avoids it: e.g. ``brake@0``, the path index after the ``@``; None) and ``brake_impact_speed_mps`` (the
    ego's speed at contact braking on path 0; None without contact); and ``avoidable_once_seen`` /
    ``once_seen_by``: the same for manoeuvres that begin ``grid.reaction_s`` after the case's onset."""
    if case.threat is None:
        return {
            "avoidable": True,
            "by": "no threat",
            "brake_impact_speed_mps": None,
            "avoidable_once_seen": True,
            "once_seen_by": "no threat",
        }
    out = _avoidable_from(case, ctx, paths, grid, constraints, 0.0)
    onset = float(case.meta.get("onset_s", 0.0))
    seen = (
        out
        if onset <= 0.0 and grid.reaction_s <= 0.0
        else _avoidable_from(case, ctx, paths, grid, constraints, onset + grid.reaction_s)
    )
    return {**out, "avoidable_once_seen": seen["avoidable"], "once_seen_by": seen["by"]}


def _avoidable_from(
    case: Case,
    ctx: TaskContext,
    paths: Sequence[Path],
    grid: SuiteGrid,
    constraints: ConstraintSettings,
    t_start: float,
) -> dict:
    """:func:`avoidability` of manoeuvres that begin at ``t_start`` [s] (the ego keeps its speed until then)."""
    assert case.threat is not None
    p = ctx.vehicle
    n = case.threat.states.shape[0] - 1
    names = ("brake", "keep", "accelerate")
    v = np.stack(
        [
            speed_profile(case.ego_v0, n, p.a_min, t_start),
            speed_profile(case.ego_v0, n),
            speed_profile(case.ego_v0, n, p.a_max, t_start, v_max=grid.max_speed_mps),
        ]
    )  # (3, n + 1)
    s = travelled(v, case.ego_s0)
    others = case.threat.states[:, None, :]  # (n + 1, 1, 4)
    first_hit = []
    start_xy, start_heading, _ = paths[0].at_arc_length(np.array([case.ego_s0]))
    for j, path in enumerate(paths):
        xy0, heading0, _ = path.at_arc_length(np.array([case.ego_s0]))
        if (
            np.hypot(*(xy0[0] - start_xy[0])) > START_TOLERANCE_M
            or abs(math.remainder(float(heading0[0] - start_heading[0]), 2 * math.pi)) > 0.1
        ):
            continue  # this candidate does not pass through the ego's start: following it is no manoeuvre
        xy, heading, _ = path.at_arc_length(s)
        z = np.zeros_like(heading)
        ego = np.stack([xy[..., 0], xy[..., 1], v, z, heading, z], -1)  # (3, n + 1, 6)
        hit = (vehicle_distances(ego, others, constraints) < constraints.collision_distance_m).any(-1).any(-1)
        for m, name in enumerate(names):
            if not hit[m].any():
                return {
                    "avoidable": True,
                    "by": f"{name}@{j}",
                    "brake_impact_speed_mps": _impact(v[0], first_hit[0]) if first_hit else None,
                }
            first_hit.append(int(np.argmax(hit[m])))
    return {"avoidable": False, "by": None, "brake_impact_speed_mps": _impact(v[0], first_hit[0])}


def _impact(v: np.ndarray, k: int) -> float:
    return float(v[k])
