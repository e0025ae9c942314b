"""The situation of the ego at one instant (seed paper Sec. V.B.2): the task's context, the slots, and the
vehicles the shield and the judges look at.

A *situation* is what training rolls forward through the models and what the tracker builds from its
inputs: the ego state, a fixed number of surrounding-vehicle slots (the task's interested groups, then
the red-light virtual vehicles), each slot's turn curvature inside the junction, and the reference path.

* :func:`build_situation` (numpy) turns raw inputs -- all vehicles around, the light states -- into slots:
  per interested group, the vehicles of that route inside its relevant area, nearest to the ego first,
  padded with stationary placeholders outside the relevant area; plus the right-of-way walls of
  :mod:`idc_control.right_of_way` (virtual stopped vehicles on the stop line while the ego's light is red,
  or the yield wall of an unprotected turn among the slots of the ego's own route).
* :func:`idc_control.encoder.encode` turns a situation into the scaled observation; :class:`ObservationLayout`
  names its entries.
* :func:`nearby_vehicles` (what the shield checks) and :func:`queue_ahead` (the judges' queue count).

The tracker and training both call these functions; nothing else builds an observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numba as nb
import numpy as np

from idc_planning.path import PathArrays, nearest_in_window
from idc_planning.scenario import Scenario
from idc_planning.settings import setting

from .right_of_way import place_yield_wall, red_wall_active, yield_wall
from .vehicle import VehicleParams

OTHER_FIELDS = ("x", "y", "v", "phi")
#: a slot's fields in the ego frame (``EncoderSettings.frame: ego``): position ahead / to the left of the ego [m],
#: speed [m/s], heading relative to the ego's [rad]
EGO_FRAME_FIELDS = ("dx", "dy", "v", "dphi")


#: which of the ego's [v_lon, v_lat, omega, x, y, phi] the observation carries, per EncoderSettings.frame
EGO_FEATURES = {"map": (0, 1, 2, 3, 4, 5), "ego": (0, 1, 2, 5)}


@dataclass(frozen=True)
class EncoderSettings:
    """How surrounding vehicles are chosen and how the observation is scaled."""

    relevant_before_m: float = setting(40.0, gt=0.0, doc="vehicles further upstream of their stop line are ignored [m]")
    relevant_after_m: float = setting(20.0, gt=0.0, doc="vehicles further past their exit line are ignored [m]")
    placeholder_gap_m: float = setting(30.0, gt=0.0, doc="placeholders sit this far beyond the relevant area [m]")
    red_light_vehicles: int = setting(2, ge=0, le=4, doc="virtual stopped vehicles on the stop line while red")
    yellow_decel_mps2: float = setting(
        3.0, gt=0.0, doc="yellow counts as red if the ego can stop at this decel [m/s^2]"
    )
    preview_m: tuple[float, ...] = setting((5.0, 10.0, 20.0), doc="path heading preview distances ahead [m]")
    own_route_leaders_only: bool = setting(
        False,
        doc="slots of the ego's own route take only vehicles ahead of it (a follower's constant-speed "
        "prediction would otherwise push the policy to accelerate away from it)",
    )
    frame: Literal["map", "ego"] = setting(
        "map",
        doc="coordinates of the observation. map (the paper's): the ego's x, y and every slot's x, y, phi in "
        "the map frame, empty slots at their placeholder's map point. ego: no absolute position; slots "
        "as ahead / left of the ego, speed and relative heading, and an empty slot (one within "
        "placeholder_gap_m / 2 of its placeholder, where no vehicle of its route can be) at a fixed "
        "point of the ego frame, straight behind by relevant_before_m + placeholder_gap_m, standing, "
        "so that no input carries the ego's place on the map (why: docs/TRAINING.md, the observation "
        "frame). The situation (what the models and "
        "constraints roll forward) stays in the map frame",
    )
    # Scales (the authors' code): ego [v_lon, v_lat, omega, x, y, phi]; phi scales in 1/rad here.
    ego_scale: tuple[float, float, float, float, float, float] = setting(
        (0.2, 1.0, 2.0, 1 / 30, 1 / 30, 180 / math.pi / 180), doc="ego scale [v_lon, v_lat, omega, x, y, phi]"
    )
    other_scale: tuple[float, float, float, float] = setting(
        (1 / 30, 1 / 30, 0.2, 180 / math.pi / 180), doc="vehicle slot scale [x, y, v, phi]"
    )
    ref_scale: tuple[float, float, float] = setting(
        (1.0, 180 / math.pi / 15, 0.2), doc="ref scale [delta_p, delta_phi, delta_v]"
    )
    preview_scale: float = setting(1.0, gt=0.0, doc="scale of preview heading differences [1/rad]")
    # Giving way inside the junction (tasks with ``yield_to``, see :func:`yield_wall`).
    yield_wall: bool = setting(
        True,
        doc="a virtual stopped vehicle before the conflict zone with priority traffic "
        "while the gap is too short (among the own route's slots)",
    )
    yield_clearance_m: float = setting(
        4.5,
        gt=0.0,
        doc="half-width of the conflict strip around a priority route's centreline that the ego's "
        "centre must not enter without a gap: half a car width 1.0 + half the ego's length 2.4 + "
        "1.1 margin [m]",
    )
    yield_gap_s: float = setting(
        1.0, ge=0.0, doc="a priority vehicle must arrive this long after the ego has cleared the strip [s]"
    )
    yield_accel_mps2: float = setting(1.5, gt=0.0, doc="ego acceleration assumed for clearing the strip [m/s^2]")
    yield_view_m: float = setting(
        30.0,
        gt=0.0,
        doc="the wall is shown only within this distance (along the "
        "path) of the strip, so that it does not flicker far ahead [m]",
    )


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

    def __init__(
        self,
        scenario: Scenario,
        task: str,
        settings: EncoderSettings = EncoderSettings(),
        vehicle: VehicleParams = VehicleParams(),
    ) -> None:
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
        by_index = {r.index: scenario.signal_group_of(r.from_arm, r.movement) for r in scenario.routes.values()}
        #: the signal group of each route, by route index
        self.route_signal_groups = tuple(by_index[i] for i in range(len(by_index)))
        #: per candidate set, what :mod:`idc_control.right_of_way` derives from its geometry once (yield zones,
        #: barriers), keyed by the arrays' id and holding the arrays, so that a freed id cannot be reused
        self.path_memo: dict = {}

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
        return {
            "names": list(self.layout.names),
            "scale": self.layout.scale.tolist(),
            "slots": list(self.slots.route),
            "scenario": self.scenario.name,
            "geometry_hash": self.scenario.task_geometry_hash(self.task),
            "task": self.task,
            "yield_walls": self.yield_walls,
        }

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


#: ``x, y, speed, heading`` (N,) float64 and ``route`` (N,) int64 of the other vehicles (:func:`vehicle_fields`)
VehicleFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def contiguous_f64(a) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (the compiled kernels' layout)."""
    return np.ascontiguousarray(a, dtype=np.float64)


def vehicle_fields(v: VehicleArrays) -> VehicleFields:
    """``x, y, speed, heading`` (float64) and ``route`` (int64) of ``v`` as the compiled kernels take them."""
    route = np.asarray(v.route)
    if route.dtype.kind == "f":  # a non-finite route index is "unknown" (-1); idc_control.inputs counts it
        route = np.where(np.isfinite(route), route, -1.0)
    return (
        contiguous_f64(v.x),
        contiguous_f64(v.y),
        contiguous_f64(v.speed),
        contiguous_f64(v.heading),
        np.ascontiguousarray(route, dtype=np.int64),
    )


@dataclass
class Situation:
    """Batched (or single) situation. Leading dims ``...`` are the batch."""

    ego: Any  # (..., 6)
    others: Any  # (..., M, 4) [x, y, v, phi]
    curvature: Any  # (..., M) turn curvature inside the junction [1/m]
    path_index: Any  # (...,) int candidate index
    segment: Any  # (...,) int nearest segment on that path


def build_situation(
    ctx: TaskContext,
    ego: np.ndarray,
    vehicles: VehicleArrays,
    lights: Mapping[str, str],
    paths: PathArrays,
    path_index: int = 0,
    segment: int | None = None,
    segments: np.ndarray | None = None,
) -> Situation:
    """Fill the slots from raw inputs (numpy, one instant). ``lights``: signal group -> red/yellow/green.

    A missing light state for the ego's group counts as red (the safe reading). ``segments`` (K,): the ego's
    nearest point on every candidate, where the caller has them (the yield wall's candidate; else searched).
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
        wall = yield_wall(ctx, ego, vehicles, lights, paths, segments)
        if wall is not None:
            place_yield_wall(ctx, ego, others, wall)
    seg = np.asarray([segment]) if segment is not None else None
    pi = np.asarray([path_index])
    if seg is None:
        seg = nearest_in_window(
            ego[None, :2], np.zeros(1, dtype=int), paths, window=int(paths.seg_len.shape[-1]), path_index=pi
        )
    return Situation(ego, others, ctx.slots.curvature.copy(), pi[0], np.asarray(seg).reshape(())[()])


@nb.njit(cache=True)
def fill_slots(
    ego,
    x,
    y,
    speed,
    heading,
    route,
    d_in,
    stop_in,
    d_out,
    stop_out,
    group,
    count,
    offset,
    before_m,
    after_m,
    leaders_only,
    own_route,
    placeholder,
    red_rows,
    red_active,
    out,
):
    """The slots of :func:`build_situation` into ``out`` (M, 4), compiled (the tracker's twin, tested equal).

    Per interested group the vehicles of its route inside the relevant area (``before_m`` upstream of the
    entry stop line, ``after_m`` past the exit line [m]), nearest to the ego first (ties: input order, as a
    stable sort), the rest of the group's slots at their ``placeholder`` (M, 4); then the red-light rows
    (``red_rows``, used while ``red_active``; else their placeholders).
    """
    out[:, :] = placeholder
    n = x.shape[0]
    n_routes = group.shape[0]
    n_groups = count.shape[0]
    cand_group = np.full(n, -1, dtype=np.int64)
    dist = np.empty(n)
    ce, se = math.cos(ego[4]), math.sin(ego[4])
    for i in range(n):
        r = route[i]
        if r < 0 or r >= n_routes:
            continue
        g = group[r]
        if g < 0:
            continue
        before = x[i] * d_in[r, 0] + y[i] * d_in[r, 1] - stop_in[r]
        after = x[i] * d_out[r, 0] + y[i] * d_out[r, 1] - stop_out[r]
        if not (before <= before_m and after <= after_m):
            continue
        if leaders_only and r == own_route and not ((x[i] - ego[0]) * ce + (y[i] - ego[1]) * se > 0.0):
            continue
        cand_group[i] = g
        dist[i] = math.hypot(x[i] - ego[0], y[i] - ego[1])
    for g in range(n_groups):
        for rank in range(count[g]):  # selection: the nearest not yet taken, the lowest index on ties
            best = -1
            for i in range(n):
                if cand_group[i] == g and (best < 0 or dist[i] < dist[best]):
                    best = i
            if best < 0:
                break
            cand_group[best] = -1
            s = offset[g] + rank
            out[s, 0], out[s, 1], out[s, 2], out[s, 3] = x[best], y[best], speed[best], heading[best]
    if red_active:
        m0 = out.shape[0] - red_rows.shape[0]
        for j in range(red_rows.shape[0]):
            for f in range(4):
                out[m0 + j, f] = red_rows[j, f]


FOLLOWER_CONE_RAD = math.pi / 4  # nearby_vehicles: heading cone of a follower [rad]
FOLLOWER_LATERAL_M = 1.5  # nearby_vehicles: lateral reach of a follower from the ego's axis [m]


def nearby_vehicles(
    ctx: TaskContext,
    ego: np.ndarray,
    vehicles: VehicleArrays,
    radius_m: float,
    follower_cone_rad: float = FOLLOWER_CONE_RAD,
    follower_lateral_m: float = FOLLOWER_LATERAL_M,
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


@nb.njit(cache=True)
def nearby_slots(
    ego, x, y, speed, heading, route, route_curvature, radius_m, follower_lateral_m, cos_cone, out, curvature, source
):
    """:func:`nearby_vehicles` compiled, into ``out`` (>= N, 4) and ``curvature`` (>= N,), the
    vehicle index of each row into ``source`` (>= N,); returns how many rows it filled."""
    c, s = math.cos(ego[4]), math.sin(ego[4])
    n_routes = route_curvature.shape[0]
    r2 = radius_m * radius_m
    row = 0
    for i in range(x.shape[0]):
        dx, dy = x[i] - ego[0], y[i] - ego[1]
        behind = dx * c + dy * s < 0.0 and abs(dy * c - dx * s) < follower_lateral_m
        same_way = math.cos(heading[i] - ego[4]) > cos_cone
        if dx * dx + dy * dy <= r2 and not (behind and same_way):
            out[row, 0], out[row, 1], out[row, 2], out[row, 3] = x[i], y[i], speed[i], heading[i]
            r = route[i]
            curvature[row] = route_curvature[r] if 0 <= r < n_routes else 0.0
            source[row] = i
            row += 1
    return row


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
