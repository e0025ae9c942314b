"""The situation of the ego at one instant, and the observation the networks see (seed paper Sec. V.B.2).

A *situation* is what training rolls forward through the models and what the tracker builds from its
inputs: the ego state, a fixed number of surrounding-vehicle slots (the task's interested groups, then
the red-light virtual vehicles), each slot's turn curvature inside the junction, and the reference path.

* :func:`build_situation` (numpy) turns raw inputs -- all vehicles around, the light states -- into slots:
  per interested group, the vehicles of that route inside its relevant area, nearest to the ego first,
  padded with stationary placeholders outside the relevant area; plus virtual stopped vehicles on the
  stop line while the ego's light is red (or yellow and the ego can still stop). Otherwise a task with
  ``yield_to`` routes (the unprotected left turn) gets a *yield wall*: a virtual stopped vehicle just before the
  strip of the oncoming lane while the gap to oncoming traffic is too short (:func:`yield_wall`), placed among
  the slots of the ego's own route like a stopped leader (:func:`place_yield_wall`). It is the paper's
  red-light device applied to the give-way rule: the networks stop for it as for the car ahead, the shield
  keeps clear of it like of any vehicle, and when the gap opens the wall goes.
* :func:`encode` (numpy or torch, batched) turns a situation into the scaled observation
  ``s = [ego, others, ref, preview]``, laid out as :class:`ObservationLayout` names it.

The tracker and training both call these two functions; nothing else builds an observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np

from idc_planning.path import PathArrays, array_module, nearest_in_window, project
from idc_planning.scenario import Scenario, wrap_angle
from idc_planning.settings import setting

from .constraints import ConstraintSettings
from .vehicle import VehicleParams

OTHER_FIELDS = ("x", "y", "v", "phi")
#: a slot's fields in the ego frame (``EncoderSettings.frame: ego``): position ahead / to the left of the ego [m],
#: speed [m/s], heading relative to the ego's [rad]
EGO_FRAME_FIELDS = ("dx", "dy", "v", "dphi")


@dataclass(frozen=True)
class EncoderSettings:
    """How surrounding vehicles are chosen and how the observation is scaled."""

    relevant_before_m: float = setting(40.0, gt=0.0, doc="vehicles further upstream of their stop line are ignored [m]")
    relevant_after_m: float = setting(20.0, gt=0.0, doc="vehicles further past their exit line are ignored [m]")
    placeholder_gap_m: float = setting(30.0, gt=0.0, doc="placeholders sit this far beyond the relevant area [m]")
    red_light_vehicles: int = setting(2, ge=0, le=4, doc="virtual stopped vehicles on the stop line while red")
    yellow_decel_mps2: float = setting(3.0, gt=0.0,
                                       doc="yellow counts as red if the ego can stop at this decel [m/s^2]")
    preview_m: tuple[float, ...] = setting((5.0, 10.0, 20.0), doc="path heading preview distances ahead [m]")
    own_route_leaders_only: bool = setting(
        False, doc="slots of the ego's own route take only vehicles ahead of it (a follower's constant-speed "
                   "prediction would otherwise push the policy to accelerate away from it)")
    frame: Literal["map", "ego"] = setting(
        "map", doc="coordinates of the observation. map (the paper's): the ego's x, y and every slot's x, y, phi in "
                   "the map frame, empty slots at their placeholder's map point. ego: no absolute position; slots "
                   "as ahead / left of the ego, speed and relative heading, and an empty slot (one within "
                   "placeholder_gap_m / 2 of its placeholder, where no vehicle of its route can be) at a fixed "
                   "point of the ego frame, straight behind by relevant_before_m + placeholder_gap_m, standing, "
                   "so that no input carries the ego's place on the map (why: docs/TRAINING.md, the observation "
                   "frame). The situation (what the models and "
                   "constraints roll forward) stays in the map frame")
    # Scales (the authors' code): ego [v_lon, v_lat, omega, x, y, phi]; phi scales in 1/rad here.
    ego_scale: tuple[float, float, float, float, float, float] = setting(
        (0.2, 1.0, 2.0, 1 / 30, 1 / 30, 180 / math.pi / 180), doc="ego scale [v_lon, v_lat, omega, x, y, phi]")
    other_scale: tuple[float, float, float, float] = setting(
        (1 / 30, 1 / 30, 0.2, 180 / math.pi / 180), doc="vehicle slot scale [x, y, v, phi]")
    ref_scale: tuple[float, float, float] = setting(
        (1.0, 180 / math.pi / 15, 0.2), doc="ref scale [delta_p, delta_phi, delta_v]")
    preview_scale: float = setting(1.0, gt=0.0, doc="scale of preview heading differences [1/rad]")
    # Giving way inside the junction (tasks with ``yield_to``, see :func:`yield_wall`).
    yield_wall: bool = setting(True, doc="a virtual stopped vehicle before the conflict zone with priority traffic "
                                         "while the gap is too short (among the own route's slots)")
    yield_clearance_m: float = setting(
        4.5, gt=0.0, doc="half-width of the conflict strip around a priority route's centreline that the ego's "
                         "centre must not enter without a gap: half a car width 1.0 + half the ego's length 2.4 + "
                         "1.1 margin [m]")
    yield_gap_s: float = setting(1.0, ge=0.0, doc="a priority vehicle must arrive this long after the ego has "
                                                  "cleared the strip [s]")
    yield_accel_mps2: float = setting(1.5, gt=0.0, doc="ego acceleration assumed for clearing the strip [m/s^2]")
    yield_view_m: float = setting(30.0, gt=0.0, doc="the wall is shown only within this distance (along the "
                                                    "path) of the strip, so that it does not flicker far ahead [m]")


@dataclass(frozen=True)
class SlotInfo:
    """What each vehicle slot stands for."""

    route: tuple[str, ...]  # route code per slot ('red' for a virtual vehicle)
    curvature: np.ndarray  # (M,) turn curvature inside the junction [1/m], signed (left positive)
    placeholder_xy: np.ndarray  # (M, 2) where an empty slot sits [m]
    placeholder_phi: np.ndarray  # (M,) its heading [rad]


@dataclass(frozen=True)
class ObservationLayout:
    """Names and scales of every observation entry."""

    names: tuple[str, ...]
    scale: np.ndarray
    n_slots: int

    @property
    def dim(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


def route_curvature(scenario: Scenario, code: str) -> float:
    """Signed turn curvature of route ``code`` inside the junction [1/m] (left positive, straight 0)."""
    radius = scenario.turn_radius_m(code)
    if math.isinf(radius):
        return 0.0
    return (1.0 if scenario.routes[code].movement == "left" else -1.0) / radius


class TaskContext:
    """Everything :func:`build_situation` and :func:`encode` need to know about a scenario task."""

    def __init__(self, scenario: Scenario, task: str, settings: EncoderSettings = EncoderSettings(),
                 vehicle: VehicleParams = VehicleParams()) -> None:
        self.scenario = scenario
        self.task = task
        self.settings = settings
        self.vehicle = vehicle
        spec = scenario.task(task)
        self.spec = spec
        self.route = scenario.task_route(task)
        self.entry_lane = scenario.lanes[spec.entry_lane]
        self.entry_arm = scenario.arms[self.entry_lane.arm]
        self.signal_group = scenario.signal_group_of(self.entry_arm.id, self.route.movement)
        #: turn curvature inside the junction of every scenario route, by route index [1/m]
        self.route_curvature = np.zeros(len(scenario.routes))
        for code, r in scenario.routes.items():
            self.route_curvature[r.index] = route_curvature(scenario, code)
        routes, curv, ph_xy, ph_phi = [], [], [], []
        for grp in spec.interested:
            r = scenario.routes[grp.route]
            k = self.route_curvature[r.index]
            lane = scenario.lanes[r.entry_lanes[0]]
            back = settings.relevant_before_m + settings.placeholder_gap_m
            for _ in range(grp.count):
                routes.append(grp.route)
                curv.append(k)
                ph_xy.append(lane.end - lane.direction * back)
                ph_phi.append(lane.heading)
        # Red-light slots: on the ego's entry lane and its neighbour; inactive = far up the entry arm.
        arm_lanes = [scenario.lanes[f"{self.entry_arm.id}_in_{i}"] for i in range(len(self.entry_arm.lanes_in))]
        i0 = self.entry_lane.index
        order = [i0] + [j for j in (i0 + 1, i0 - 1) if 0 <= j < len(arm_lanes)]
        self.red_lanes = [arm_lanes[order[j % len(order)]] for j in range(settings.red_light_vehicles)]
        for lane in self.red_lanes:
            routes.append("red")
            curv.append(0.0)
            ph_xy.append(lane.start)
            ph_phi.append(lane.heading)
        self.slots = SlotInfo(tuple(routes), np.array(curv), np.array(ph_xy).reshape(-1, 2), np.array(ph_phi))
        #: ego frame: where an empty slot is shown [dx, dy, v, dphi], and how near its placeholder a slot counts
        #: as empty [m] (vehicles of a slot's route lie at least placeholder_gap_m from it)
        behind = settings.relevant_before_m + settings.placeholder_gap_m
        self.empty_slot_ego_frame = np.array([-behind, 0.0, 0.0, 0.0])
        self.empty_slot_radius_m = 0.5 * settings.placeholder_gap_m
        self.n_interested = len(routes) - settings.red_light_vehicles
        self.layout = self._layout()
        self.route_table = _RouteTable.build(scenario, spec.interested)

    def _layout(self) -> ObservationLayout:
        s = self.settings
        fields = ("v_lon", "v_lat", "omega", "x", "y", "phi")
        keep = EGO_FEATURES[s.frame]
        names = [f"ego.{fields[i]}" for i in keep]
        scale = [s.ego_scale[i] for i in keep]
        counters: dict[str, int] = {}
        slot_fields = OTHER_FIELDS if s.frame == "map" else EGO_FRAME_FIELDS
        for r in self.slots.route:
            j = counters.get(r, 0)
            counters[r] = j + 1
            names += [f"{r}{j}.{f}" for f in slot_fields]
            scale += list(s.other_scale)
        names += ["ref.delta_p", "ref.delta_phi", "ref.delta_v"]
        scale += list(s.ref_scale)
        names += [f"preview.{d:g}m" for d in s.preview_m]
        scale += [s.preview_scale] * len(s.preview_m)
        return ObservationLayout(tuple(names), np.asarray(scale), len(self.slots.route))

    def describe(self) -> dict:
        """Plain description stored in checkpoints (the train/serve contract)."""
        return {"names": list(self.layout.names), "scale": self.layout.scale.tolist(),
                "slots": list(self.slots.route), "scenario": self.scenario.name,
                "geometry_hash": self.scenario.task_geometry_hash(self.task), "task": self.task,
                "yield_walls": self.yield_walls}

    @property
    def own_route_slots(self) -> slice | None:
        """The slots of the ego's own route among the others (None if the task does not watch its own route)."""
        g = int(self.route_table.group[self.route.index])
        if g < 0:
            return None
        lo = int(self.route_table.offset[g])
        return slice(lo, lo + int(self.route_table.count[g]))

    @property
    def yield_walls(self) -> list[str]:
        """Priority routes whose yield wall this observation shows (empty: none)."""
        return list(self.spec.yield_to) if self.settings.yield_wall else []


@dataclass(frozen=True)
class _RouteTable:
    """Per scenario route index: relevant-area geometry and the interested group it fills (-1: none)."""

    d_in: np.ndarray  # (R, 2) outward direction of the entry arm
    stop_in: np.ndarray  # (R,) its stop-line distance [m]
    d_out: np.ndarray  # (R, 2) outward direction of the exit arm
    stop_out: np.ndarray  # (R,)
    group: np.ndarray  # (R,) interested group index or -1
    count: np.ndarray  # (G,) slots per group
    offset: np.ndarray  # (G,) first slot of each group

    @classmethod
    def build(cls, sc: Scenario, interested) -> "_RouteTable":
        n = len(sc.routes)
        d_in, stop_in, d_out, stop_out = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2)), np.zeros(n)
        for r in sc.routes.values():
            a, b = sc.arms[r.from_arm], sc.arms[r.to_arm]
            d_in[r.index] = (math.cos(math.radians(a.direction_deg)), math.sin(math.radians(a.direction_deg)))
            d_out[r.index] = (math.cos(math.radians(b.direction_deg)), math.sin(math.radians(b.direction_deg)))
            stop_in[r.index], stop_out[r.index] = a.stop_line_m, b.stop_line_m
        group = np.full(n, -1)
        for gi, grp in enumerate(interested):
            group[sc.routes[grp.route].index] = gi
        count = np.array([grp.count for grp in interested], dtype=int)
        offset = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(int)
        return cls(d_in, stop_in, d_out, stop_out, group, count, offset)


@dataclass(frozen=True)
class VehicleArrays:
    """Surrounding vehicles, struct of arrays (N,): centre position [m], heading [rad], speed [m/s]."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    route: np.ndarray  # int route index (scenario.routes[code].index); -1 unknown
    length: np.ndarray | None = None  # [m]
    width: np.ndarray | None = None  # [m]
    ids: list[str] | tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.x)

    @classmethod
    def empty(cls) -> "VehicleArrays":
        z = np.zeros(0)
        return cls(z, z, z, z, np.zeros(0, dtype=int), z, z, [])


@dataclass
class Situation:
    """Batched (or single) situation. Leading dims ``...`` are the batch."""

    ego: Any  # (..., 6)
    others: Any  # (..., M, 4) [x, y, v, phi]
    curvature: Any  # (..., M) turn curvature inside the junction [1/m]
    path_index: Any  # (...,) int candidate index
    segment: Any  # (...,) int nearest segment on that path


@dataclass(frozen=True)
class YieldZone:
    """Where a candidate path of a task crosses the lane strip of a priority route (straight, so its centreline
    is the line through its entry lane's stop-line point along its direction)."""

    route_index: int
    signal_group: str
    origin: np.ndarray  # (2,) the priority route's stop-line point [m]
    direction: np.ndarray  # (2,) its travel direction
    cross_along: float  # the crossing, as a distance along ``direction`` from ``origin`` [m]
    s_in: float  # arc length on the candidate path where the ego's centre enters the strip [m]
    s_out: float  # ... and leaves it [m]
    v_max: float  # the path's lowest expected speed in the strip: the ego crosses no faster [m/s]
    wall: np.ndarray  # (4,) the virtual stopped vehicle [x, y, v = 0, phi] that holds the ego before s_in
    side: float = 1.0  # the side of the priority lane the path comes from: +1 left of its direction, -1 right


def yield_zones(ctx: TaskContext, paths: PathArrays, k: int = 0) -> list[YieldZone]:
    """The task's :class:`YieldZone` per ``yield_to`` route on candidate path ``k`` of ``paths`` (numpy), cached
    per arrays and path."""
    key = (id(paths.xy), k)
    cache = ctx.__dict__.setdefault("_yield_zones", {})
    if key in cache:
        return cache[key][1]
    zones = []
    n = int(paths.n_points[k])
    xy, s_arc, heading = np.asarray(paths.xy[k, :n]), np.asarray(paths.s[k, :n]), np.asarray(paths.heading[k, :n])
    for code in ctx.spec.yield_to:
        r = ctx.scenario.routes[code]
        lane = ctx.scenario.lanes[r.entry_lanes[0]]
        d = lane.direction
        rel = xy - lane.end
        lateral = np.abs(rel[:, 0] * -d[1] + rel[:, 1] * d[0])
        inside = np.flatnonzero(lateral < ctx.settings.yield_clearance_m)
        if not len(inside):
            continue
        i_in, i_out = int(inside[0]), int(inside[-1])
        i_cross = int(inside[np.argmin(lateral[inside])])
        # the wall's centre ahead of s_in by the circle-constraint stand-off, so that the ego's centre stops at s_in
        stand_off = 2.0 * _CIRCLES.circle_offset_m + _CIRCLES.veh_safe_distance_m
        i_wall = int(np.searchsorted(s_arc, s_arc[i_in] + stand_off).clip(0, n - 1))
        wall = np.array([xy[i_wall, 0], xy[i_wall, 1], 0.0, wrap_angle(heading[i_wall])])
        v_max = float(np.asarray(paths.speed[k, i_in:i_out + 1]).min())
        side = 1.0 if rel[i_in, 0] * -d[1] + rel[i_in, 1] * d[0] >= 0.0 else -1.0
        zones.append(YieldZone(r.index, ctx.scenario.signal_group_of(r.from_arm, r.movement), lane.end.copy(),
                               d.copy(), float(rel[i_cross] @ d), float(s_arc[i_in]), float(s_arc[i_out]), v_max,
                               wall, side))
    cache[key] = (paths.xy, zones)  # keeps the arrays alive so that their id stays theirs
    return zones


_CIRCLES = ConstraintSettings()  # the vehicle-circle geometry the wall's stand-off follows
#: the chain of virtual cars in a priority lane (:func:`yield_barrier`): it reaches this far [m] along the lane
#: beyond the candidates' crossings, and stands this far [m] off the lane's centre towards the ego's side
YIELD_CHAIN_SPAN_M = 8.0
YIELD_CHAIN_OFFSET_M = 0.5
#: the ego held by a yield wall stops with its centre at the strip's edge (s_in), give or take the shield's
#: tolerance: it is committed (no wall) only when it could not stop within this far [m] past the edge, not when
#: it creeps up to the edge
YIELD_COMMIT_M = 1.0


def time_to_cover(distance: float, v0: float, accel: float, v_max: float) -> float:
    """Time [s] to cover ``distance`` [m] from speed ``v0`` [m/s] accelerating at ``accel`` [m/s^2] up to
    ``v_max`` [m/s] (inf if it never gets there)."""
    if distance <= 0.0:
        return 0.0
    v0 = max(v0, 0.0)
    if accel <= 0.0 or v0 >= v_max:
        return distance / v0 if v0 > 1e-3 else math.inf
    t1 = (v_max - v0) / accel
    d1 = v0 * t1 + 0.5 * accel * t1 * t1
    if distance <= d1:
        return (-v0 + math.sqrt(v0 * v0 + 2.0 * accel * distance)) / accel
    return t1 + (distance - d1) / v_max


def nearest_candidate(ego: np.ndarray, paths: PathArrays) -> tuple[int, int]:
    """The candidate path nearest to the ego's centre and its nearest point there: ``(k, point)``."""
    xy = np.asarray(paths.xy)
    d2 = (xy[..., 0] - ego[0]) ** 2 + (xy[..., 1] - ego[1]) ** 2  # (K, N), padded points repeat the last
    k, seg = divmod(int(np.argmin(d2)), d2.shape[1])
    return k, min(seg, int(paths.n_points[k]) - 1)


def yield_wall(ctx: TaskContext, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str],
               paths: PathArrays) -> np.ndarray | None:
    """The virtual stopped vehicle (4,) that holds the ego before a priority route's conflict strip, or None:
    the wall of :func:`yield_conflict`'s zone."""
    zone = yield_conflict(ctx, ego, vehicles, lights, paths)
    return None if zone is None else zone.wall


def yield_barrier(ctx: TaskContext, paths: PathArrays, route_index: int) -> np.ndarray:
    """What the shield keeps clear of while a yield wall holds the ego before priority route ``route_index``
    (J, 4) [x, y, v = 0, phi]: the wall of every candidate path that crosses the route's strip, and a chain of
    virtual cars standing in the priority lane over the stretch the candidates cross (``YIELD_CHAIN_SPAN_M``
    either side), ``YIELD_CHAIN_OFFSET_M`` towards the ego's side, spaced so that their circles are evenly
    ``2 * circle_offset_m`` apart. One wall point alone can be steered around, into the lane; the chain cannot:
    the ego's circles keep the shield's distance from the chain's."""
    key = ("barrier", id(paths.xy), route_index)
    cache = ctx.__dict__.setdefault("_yield_zones", {})
    if key in cache:
        return cache[key][1]
    zones = [z for k in range(int(paths.xy.shape[0])) for z in yield_zones(ctx, paths, k)
             if z.route_index == route_index]
    if not zones:
        return np.zeros((0, 4))
    z0 = zones[0]
    spacing = 4.0 * _CIRCLES.circle_offset_m
    lo = min(z.cross_along for z in zones) - YIELD_CHAIN_SPAN_M
    hi = max(z.cross_along for z in zones) + YIELD_CHAIN_SPAN_M
    along = np.arange(lo, hi + 1e-9, spacing)
    normal = np.array([-z0.direction[1], z0.direction[0]]) * z0.side * YIELD_CHAIN_OFFSET_M
    chain = np.zeros((len(along), 4))
    chain[:, :2] = z0.origin + along[:, None] * z0.direction + normal
    chain[:, 3] = math.atan2(z0.direction[1], z0.direction[0])
    out = np.vstack([np.array([z.wall for z in zones]), chain])
    cache[key] = (paths.xy, out)
    return out


def yield_conflict(ctx: TaskContext, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str],
                   paths: PathArrays) -> YieldZone | None:
    """The zone of the priority route whose conflict strip the ego must not enter now, or None.

    Gap acceptance against constant-acceleration arrivals: the ego (from its speed, at ``yield_accel_mps2`` up to
    the path speed) must have left the strip ``yield_gap_s`` before any priority vehicle reaches it (from its
    speed; accelerating at the traffic's accel while its light is green). A priority vehicle that has passed the
    crossing, or that stands before its stop line at red or yellow and can stop there, is no threat. Once the
    ego cannot stop before the strip any more (at ``yellow_decel_mps2``, within ``YIELD_COMMIT_M`` past its
    edge) or its centre is that far in it, it is committed: no wall (it must not stop inside the strip).
    The strip and the wall are those of the candidate path nearest to the ego (:func:`nearest_candidate`): an ego
    on an outer candidate measured on path 0 would reach the strip's edge before path 0 says so.
    """
    s = ctx.settings
    if not (s.yield_wall and ctx.spec.yield_to):
        return None
    k, seg = nearest_candidate(ego, paths)
    zones = yield_zones(ctx, paths, k)
    if not zones:
        return None
    s_ego = float(paths.s[k, seg])
    v = max(float(ego[2]), 0.0)
    traffic = ctx.scenario.spec.traffic.vehicle
    route = np.asarray(vehicles.route, int) if len(vehicles.x) else np.zeros(0, int)
    for z in zones:
        room = z.s_in - s_ego
        stopping_m = v * v / (2.0 * s.yellow_decel_mps2)
        if room < -YIELD_COMMIT_M or room > s.yield_view_m or stopping_m > room + YIELD_COMMIT_M:
            continue
        t_clear = time_to_cover(z.s_out - s_ego, v, s.yield_accel_mps2, max(z.v_max, 1.0))
        green = lights.get(z.signal_group, "red") == "green"
        for i in np.flatnonzero(route == z.route_index):
            along = (vehicles.x[i] - z.origin[0]) * z.direction[0] + (vehicles.y[i] - z.origin[1]) * z.direction[1]
            to_cross = z.cross_along - along
            if to_cross < -s.yield_clearance_m:
                continue  # past the crossing
            vi = max(float(vehicles.speed[i]), 0.0)
            if along < 0.0 and not green and vi * vi / (2.0 * traffic.decel_mps2) < -along:
                continue  # will stop at its stop line
            t_arrive = time_to_cover(to_cross - s.yield_clearance_m, vi, traffic.accel_mps2 if green else 0.0,
                                     traffic.max_speed_mps)
            if t_arrive < t_clear + s.yield_gap_s:
                return z
    return None


def crossing_on_red(ctx: TaskContext, x: np.ndarray, y: np.ndarray, speed: np.ndarray, route: np.ndarray,
                    lights: Mapping[str, str]) -> np.ndarray:
    """Per vehicle (N,) (positions [m], speeds [m/s], scenario route indices): whether it goes on through the
    junction against its light: its route's signal is not green (a missing state counts as red) and it is
    inside the junction (it entered on red, or is still clearing), or it approaches its stop line faster than
    it could stop there braking at the traffic's ``decel_mps2`` (a red-light runner). A vehicle of unknown
    route: False. The shield keeps a standing ego out of such a car's predicted path
    (:attr:`~idc_control.shield.ShieldSettings.stopping_side_traffic`)."""
    rt = ctx.route_table
    route = np.asarray(route, dtype=int)
    n_routes = len(rt.stop_in)
    known = (route >= 0) & (route < n_routes)
    r = np.where(known, route, 0)
    groups = ctx.__dict__.get("_route_signal_groups")
    if groups is None:
        by_index = {sr.index: ctx.scenario.signal_group_of(sr.from_arm, sr.movement)
                    for sr in ctx.scenario.routes.values()}
        groups = ctx.__dict__["_route_signal_groups"] = tuple(by_index[i] for i in range(n_routes))
    green = np.array([lights.get(g, "red") == "green" for g in groups], dtype=bool)  # per route (R,)
    x, y = np.asarray(x, float), np.asarray(y, float)
    before = x * rt.d_in[r, 0] + y * rt.d_in[r, 1] - rt.stop_in[r]  # > 0: upstream of its stop line
    after = x * rt.d_out[r, 0] + y * rt.d_out[r, 1] - rt.stop_out[r]  # > 0: out past its exit line
    v = np.maximum(np.asarray(speed, float), 0.0)
    decel = ctx.scenario.spec.traffic.vehicle.decel_mps2
    inside = (before <= 0.0) & (after <= 0.0)
    cannot_stop = (before > 0.0) & (v * v > 2.0 * decel * before)
    return known & ~green[r] & (inside | cannot_stop)


def place_yield_wall(ctx: TaskContext, ego: np.ndarray, others: np.ndarray, wall: np.ndarray) -> None:
    """Put the yield ``wall`` (4,) into ``others`` (M, 4) in place: as a stopped vehicle of the ego's own route
    (its group's slots stay ordered nearest first; the farthest drops out), so that the networks meet it as the
    stopped leader they know; in the first red-light slot if the task does not watch its own route."""
    own = ctx.own_route_slots
    if own is None:
        if ctx.red_lanes:
            others[ctx.n_interested] = wall
        return
    block = others[own]
    n = len(block)
    dist = np.hypot(block[:, 0] - ego[0], block[:, 1] - ego[1])
    k = int(np.searchsorted(dist, math.hypot(wall[0] - ego[0], wall[1] - ego[1])))
    if k < n:
        block[k + 1:] = block[k:n - 1].copy()
        block[k] = wall


def red_wall_active(ctx: TaskContext, ego: np.ndarray, light: str) -> bool:
    d_out = ctx.entry_lane.direction * -1.0
    ahead_of_stop = float(np.dot(ego[:2], d_out)) - ctx.entry_arm.stop_line_m  # > 0: upstream of stop line
    front_gap = ahead_of_stop - 0.5 * ctx.vehicle.length
    if front_gap < -0.5:
        return False  # already entered
    if light == "green":
        return False
    if light == "yellow":
        v = max(float(ego[2]), 0.0)
        return front_gap >= v * v / (2.0 * ctx.settings.yellow_decel_mps2)
    return True  # red, or a value that is no light state


def build_situation(ctx: TaskContext, ego: np.ndarray, vehicles: VehicleArrays,
                    lights: Mapping[str, str], paths: PathArrays, path_index: int = 0,
                    segment: int | None = None) -> Situation:
    """Fill the slots from raw inputs (numpy, one instant). ``lights``: signal group -> red/yellow/green.

    A missing light state for the ego's group counts as red (the safe reading).
    """
    s = ctx.settings
    ego = np.asarray(ego, dtype=float)
    others = np.zeros((ctx.layout.n_slots, 4))
    others[:, :2] = ctx.slots.placeholder_xy
    others[:, 3] = ctx.slots.placeholder_phi
    if len(vehicles.x):
        rt = ctx.route_table
        route = np.asarray(vehicles.route, dtype=int)
        known = (route >= 0) & (route < len(rt.group))
        r = np.where(known, route, 0)
        x, y = np.asarray(vehicles.x, float), np.asarray(vehicles.y, float)
        before = x * rt.d_in[r, 0] + y * rt.d_in[r, 1] - rt.stop_in[r]
        after = x * rt.d_out[r, 0] + y * rt.d_out[r, 1] - rt.stop_out[r]
        group = np.where(known, rt.group[r], -1)
        ok = (group >= 0) & (before <= s.relevant_before_m) & (after <= s.relevant_after_m)
        if s.own_route_leaders_only:
            ahead = (x - ego[0]) * math.cos(ego[4]) + (y - ego[1]) * math.sin(ego[4]) > 0.0
            ok &= ahead | (route != ctx.route.index)
        keep = np.flatnonzero(ok)
        if len(keep):
            g = group[keep]
            dist = np.hypot(x[keep] - ego[0], y[keep] - ego[1])
            order = np.lexsort((dist, g))  # by group, nearest to the ego first
            keep, g = keep[order], g[order]
            rank = np.arange(len(g)) - np.searchsorted(g, g)  # position within its group
            take = rank < rt.count[g]
            slots = rt.offset[g[take]] + rank[take]
            sel = keep[take]
            others[slots, 0], others[slots, 1] = x[sel], y[sel]
            others[slots, 2] = np.asarray(vehicles.speed, float)[sel]
            others[slots, 3] = np.asarray(vehicles.heading, float)[sel]
    slot = ctx.n_interested
    if ctx.red_lanes and red_wall_active(ctx, ego, lights.get(ctx.signal_group, "red")):
        for j, lane in enumerate(ctx.red_lanes):
            c = lane.end + lane.direction * (0.5 * ctx.vehicle.length)
            others[slot + j] = (c[0], c[1], 0.0, lane.heading)
    else:
        wall = yield_wall(ctx, ego, vehicles, lights, paths)
        if wall is not None:
            place_yield_wall(ctx, ego, others, wall)
    seg = np.asarray([segment]) if segment is not None else None
    pi = np.asarray([path_index])
    if seg is None:
        seg = nearest_in_window(ego[None, :2], np.zeros(1, dtype=int), paths, window=int(paths.seg_len.shape[-1]),
                                path_index=pi)
    return Situation(ego, others, ctx.slots.curvature.copy(), pi[0], np.asarray(seg).reshape(())[()])


FOLLOWER_CONE_RAD = math.pi / 4  # nearby_vehicles: heading cone of a follower [rad]
FOLLOWER_LATERAL_M = 1.5  # nearby_vehicles: lateral reach of a follower from the ego's axis [m]


def nearby_vehicles(ctx: TaskContext, ego: np.ndarray, vehicles: VehicleArrays, radius_m: float,
                    follower_cone_rad: float = FOLLOWER_CONE_RAD, follower_lateral_m: float = FOLLOWER_LATERAL_M
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Every real vehicle within ``radius_m`` [m] of the ego as slots (M, 4) = [x, y, v, phi] and their
    turn curvature (M,) [1/m]: what the safety shield checks, whatever the task's interested groups are.

    Followers (behind the ego's centre, within ``follower_lateral_m`` of its axis and heading within
    ``follower_cone_rad`` of it) are left out: a constant-speed prediction of a follower runs into any
    braking ego, and keeping clear of the car ahead is the follower's duty. Cars passing in the next lane
    stay in. Vehicles of unknown route get curvature 0 (straight on).
    """
    if not len(vehicles.x):
        return np.zeros((0, 4)), np.zeros(0)
    x, y = np.asarray(vehicles.x, float), np.asarray(vehicles.y, float)
    heading = np.asarray(vehicles.heading, float)
    dx, dy = x - ego[0], y - ego[1]
    c, s = math.cos(ego[4]), math.sin(ego[4])
    behind = (dx * c + dy * s < 0.0) & (np.abs(dy * c - dx * s) < follower_lateral_m)
    same_way = np.cos(heading - ego[4]) > math.cos(follower_cone_rad)
    near = (dx * dx + dy * dy <= radius_m * radius_m) & ~(behind & same_way)
    idx = np.flatnonzero(near)
    route = np.asarray(vehicles.route, dtype=int)[idx]
    known = (route >= 0) & (route < len(ctx.route_curvature))
    curv = np.where(known, ctx.route_curvature[np.where(known, route, 0)], 0.0)
    others = np.stack([x[idx], y[idx], np.asarray(vehicles.speed, float)[idx], heading[idx]], -1)
    return others, curv


def queue_ahead(ctx: TaskContext, ego: np.ndarray, vehicles: VehicleArrays) -> int:
    """How many vehicles of the ego's own route are ahead of it and have not left the junction yet: the queue
    it waits behind, at its stop line and (an unprotected turn) in the box. Ahead = nearer the stop line along
    the entry arm than the ego (``ego`` = [p_x, p_y, ...] [m]); left = beyond the exit arm's stop line."""
    if not len(vehicles.x):
        return 0
    rt, i = ctx.route_table, ctx.route.index
    x, y = np.asarray(vehicles.x, float), np.asarray(vehicles.y, float)
    outward = x * rt.d_in[i, 0] + y * rt.d_in[i, 1]  # along the entry arm, away from the junction [m]
    exited = x * rt.d_out[i, 0] + y * rt.d_out[i, 1] > rt.stop_out[i]  # beyond the exit arm's stop line
    ahead = outward < float(ego[0] * rt.d_in[i, 0] + ego[1] * rt.d_in[i, 1])
    own = np.asarray(vehicles.route, dtype=int) == i
    return int(np.count_nonzero(own & ahead & ~exited))


def _gather_heading_ahead(arrays: PathArrays, path_index: Any, segment: Any, distance: float) -> Any:
    xp = array_module(arrays.s)
    ds = arrays.s[path_index, 1] - arrays.s[path_index, 0]
    n = arrays.s.shape[-1]
    if xp is np:
        ahead = np.clip(segment + np.round(distance / ds).astype(int), 0, n - 1)
    else:
        ahead = xp.clamp(segment + xp.round(distance / ds).long(), 0, n - 1)
    return arrays.heading[path_index, ahead]


def ref_errors(ego: Any, arrays: PathArrays, path_index: Any, segment: Any):
    """Path query at the ego position: (delta_p, delta_phi, delta_v, query). Batched, numpy or torch."""
    q = project(ego[..., :2], segment, arrays, path_index)
    delta_p = q.lateral_error
    delta_phi = wrap_angle(ego[..., 4] - q.heading)
    delta_v = ego[..., 2] - q.speed
    return delta_p, delta_phi, delta_v, q


def encode(ctx: TaskContext, sit: Situation, arrays: PathArrays, ref: tuple | None = None) -> Any:
    """Scaled observation (..., D) of a (batched) situation; numpy or torch, differentiable in torch.

    ``ref`` may pass the :func:`ref_errors` of ``sit`` when the caller has them already.
    """
    xp = array_module(sit.ego)
    ego = sit.ego
    dp, dphi, dv, _ = ref if ref is not None else ref_errors(ego, arrays, sit.path_index, sit.segment)
    feat = [ego[..., 2], ego[..., 3], ego[..., 5], ego[..., 0], ego[..., 1], ego[..., 4]]  # v_lon v_lat omega x y phi
    ego_feat = xp.stack([feat[i] for i in EGO_FEATURES[ctx.settings.frame]], -1)
    batch_shape = ego.shape[:-1]
    slots = sit.others if ctx.settings.frame == "map" else slots_in_ego_frame(ctx, ego, sit.others)
    others = slots.reshape(*batch_shape, -1)
    preview = [wrap_angle(_gather_heading_ahead(arrays, sit.path_index, sit.segment, d) - ego[..., 4])
               for d in ctx.settings.preview_m]
    parts = [ego_feat, others, xp.stack([dp, dphi, dv] + preview, -1)]
    obs = xp.concatenate(parts, -1) if xp is np else xp.cat(parts, -1)
    return obs * (ctx.layout.scale if xp is np else _as_tensor(ctx.layout.scale, obs))


#: which of the ego's [v_lon, v_lat, omega, x, y, phi] the observation carries, per EncoderSettings.frame
EGO_FEATURES = {"map": (0, 1, 2, 3, 4, 5), "ego": (0, 1, 2, 5)}


def slots_in_ego_frame(ctx: TaskContext, ego: Any, others: Any) -> Any:
    """Slots (..., M, 4) ``[x, y, v, phi]`` of the map frame as ``[dx, dy, v, dphi]`` of the ego's frame (ahead,
    left [m], speed [m/s], heading minus the ego's [rad]); an empty slot (within ``ctx.empty_slot_radius_m`` of
    its placeholder) becomes ``ctx.empty_slot_ego_frame``. numpy or torch (differentiable)."""
    xp = array_module(ego)
    torch_like = xp is not np
    ph = ctx.slots.placeholder_xy if not torch_like else _as_tensor(ctx.slots.placeholder_xy, others)
    empty_row = ctx.empty_slot_ego_frame if not torch_like else _as_tensor(ctx.empty_slot_ego_frame, others)
    phi = ego[..., 4:5]
    c, s = xp.cos(phi), xp.sin(phi)
    dx, dy = others[..., 0] - ego[..., 0:1], others[..., 1] - ego[..., 1:2]
    rel = xp.stack([c * dx + s * dy, c * dy - s * dx, others[..., 2], wrap_angle(others[..., 3] - phi)], -1)
    off = others[..., :2] - ph
    empty = (off[..., 0] ** 2 + off[..., 1] ** 2 < ctx.empty_slot_radius_m ** 2)[..., None]
    return xp.where(empty, empty_row, rel)


_TENSORS: dict = {}


def _as_tensor(a: np.ndarray, like: Any) -> Any:
    """``a`` as a tensor of ``like``'s dtype and device, converted once and cached. The cache holds ``a`` itself:
    an id is only unique while its object lives (a freed array's id was reused by another: wrong shapes)."""
    key = (id(a), like.dtype, like.device)
    hit = _TENSORS.get(key)
    if hit is None or hit[0] is not a:
        import torch

        hit = _TENSORS[key] = (a, torch.as_tensor(a, dtype=like.dtype, device=like.device))
    return hit[1]
