"""Right of way at the junction: the give-way rule of an unprotected turn and the red light, as the situation,
the shield and the judges apply them.

* The *yield wall* (:func:`yield_wall`): a task with ``yield_to`` routes (the unprotected left turn) is held by a
  virtual stopped vehicle just before the strip of the oncoming lane while the gap to oncoming traffic is too
  short (gap acceptance against constant-acceleration arrivals, :func:`yield_conflict`), placed among the slots
  of the ego's own route like a stopped leader (:func:`place_yield_wall`). It is the paper's red-light device
  applied to the give-way rule: the networks stop for it as for the car ahead; the shield keeps clear of it, of
  every candidate's wall and of a chain of virtual cars in the priority lane (:func:`yield_barrier`).
* The red-light wall (:func:`red_wall_active`, compiled twin :func:`red_wall_active_kernel`): while the ego's
  light is red (or yellow and it can still stop), virtual stopped vehicles stand on its stop line.
* Cars that go on against their light (:func:`crossing_on_red`): the shield keeps a standing ego out of their
  path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

import numba as nb
import numpy as np

from idc_planning.path import PathArrays
from idc_planning.scenario import wrap_angle

from .constraints import ConstraintSettings

if TYPE_CHECKING:
    from .situation import TaskContext, VehicleArrays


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
    cache = ctx.path_memo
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
        v_max = float(np.asarray(paths.speed[k, i_in : i_out + 1]).min())
        side = 1.0 if rel[i_in, 0] * -d[1] + rel[i_in, 1] * d[0] >= 0.0 else -1.0
        zones.append(
            YieldZone(
                r.index,
                ctx.scenario.signal_group_of(r.from_arm, r.movement),
                lane.end.copy(),
                d.copy(),
                float(rel[i_cross] @ d),
                float(s_arc[i_in]),
                float(s_arc[i_out]),
                v_max,
                wall,
                side,
            )
        )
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


def nearest_candidate(ego: np.ndarray, paths: PathArrays, segments: np.ndarray | None = None) -> tuple[int, int]:
    """The candidate path nearest to the ego's centre and its nearest point there: ``(k, point)``. With
    ``segments`` (K,), the ego's nearest point per candidate as the caller found it (the tracker's segment walk),
    only those K points are compared; without, every point of every candidate is searched."""
    if segments is not None:
        seg = np.minimum(np.asarray(segments, dtype=np.int64), np.asarray(paths.n_points) - 1)
        pts = np.asarray(paths.xy)[np.arange(len(seg)), seg]
        k = int(np.argmin((pts[:, 0] - ego[0]) ** 2 + (pts[:, 1] - ego[1]) ** 2))
        return k, int(seg[k])
    xy = np.asarray(paths.xy)
    d2 = (xy[..., 0] - ego[0]) ** 2 + (xy[..., 1] - ego[1]) ** 2  # (K, N), padded points repeat the last
    k, seg = divmod(int(np.argmin(d2)), d2.shape[1])
    return k, min(seg, int(paths.n_points[k]) - 1)


def yield_wall(
    ctx: TaskContext,
    ego: np.ndarray,
    vehicles: VehicleArrays,
    lights: Mapping[str, str],
    paths: PathArrays,
    segments: np.ndarray | None = None,
) -> np.ndarray | None:
    """The virtual stopped vehicle (4,) that holds the ego before a priority route's conflict strip, or None:
    the wall of :func:`yield_conflict`'s zone."""
    zone = yield_conflict(ctx, ego, vehicles, lights, paths, segments)
    return None if zone is None else zone.wall


def yield_barrier(ctx: TaskContext, paths: PathArrays, route_index: int) -> np.ndarray:
    """What the shield keeps clear of while a yield wall holds the ego before priority route ``route_index``
    (J, 4) [x, y, v = 0, phi]: the wall of every candidate path that crosses the route's strip, and a chain of
    virtual cars standing in the priority lane over the stretch the candidates cross (``YIELD_CHAIN_SPAN_M``
    either side), ``YIELD_CHAIN_OFFSET_M`` towards the ego's side, spaced so that their circles are evenly
    ``2 * circle_offset_m`` apart. One wall point alone can be steered around, into the lane; the chain cannot:
    the ego's circles keep the shield's distance from the chain's."""
    key = ("barrier", id(paths.xy), route_index)
    cache = ctx.path_memo
    if key in cache:
        return cache[key][1]
    zones = [
        z for k in range(int(paths.xy.shape[0])) for z in yield_zones(ctx, paths, k) if z.route_index == route_index
    ]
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


def yield_conflict(
    ctx: TaskContext,
    ego: np.ndarray,
    vehicles: VehicleArrays,
    lights: Mapping[str, str],
    paths: PathArrays,
    segments: np.ndarray | None = None,
) -> YieldZone | None:
    """The zone of the priority route whose conflict strip the ego must not enter now, or None.

    Gap acceptance against constant-acceleration arrivals: the ego (from its speed, at ``yield_accel_mps2`` up to
    the path speed) must have left the strip ``yield_gap_s`` before any priority vehicle reaches it (from its
    speed; accelerating at the traffic's accel while its light is green). A priority vehicle that has passed the
    crossing, or that stands before its stop line at red or yellow and can stop there, is no threat. Once the
    ego cannot stop before the strip any more (at ``yellow_decel_mps2``, within ``YIELD_COMMIT_M`` past its
    edge) or its centre is that far in it, it is committed: no wall (it must not stop inside the strip).
    The strip and the wall are those of the candidate path nearest to the ego (:func:`nearest_candidate`): an ego
    on an outer candidate measured on path 0 would reach the strip's edge before path 0 says so.
    ``segments`` (K,): the ego's nearest point per candidate, if the caller has them (else searched).
    """
    s = ctx.settings
    if not (s.yield_wall and ctx.spec.yield_to):
        return None
    k, seg = nearest_candidate(ego, paths, segments)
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
            t_arrive = time_to_cover(
                to_cross - s.yield_clearance_m, vi, traffic.accel_mps2 if green else 0.0, traffic.max_speed_mps
            )
            if t_arrive < t_clear + s.yield_gap_s:
                return z
    return None


def crossing_on_red(
    ctx: TaskContext, x: np.ndarray, y: np.ndarray, speed: np.ndarray, route: np.ndarray, lights: Mapping[str, str]
) -> np.ndarray:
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
    green = np.array([lights.get(g, "red") == "green" for g in ctx.route_signal_groups], dtype=bool)  # (R,)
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
        block[k + 1 :] = block[k : n - 1].copy()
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


#: light state of the ego's signal group -> code the kernels read (anything else: red, 0)
LIGHT_CODE = {"red": 0, "yellow": 1, "green": 2}


@nb.njit(cache=True)
def red_wall_active_kernel(ego, d_out, stop_line, half_length, yellow_decel, light):
    """:func:`red_wall_active` compiled, with the light as a code (:data:`LIGHT_CODE`; any other: red)."""
    front_gap = (ego[0] * d_out[0] + ego[1] * d_out[1]) - stop_line - half_length
    if front_gap < -0.5:
        return False
    if light == 2:
        return False
    if light == 1:
        v = max(ego[2], 0.0)
        return front_gap >= v * v / (2.0 * yellow_decel)
    return True  # red, or any other code
