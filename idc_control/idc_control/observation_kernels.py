"""Compiled (numba) observation of one ego state against every candidate path, for the 10 Hz loop.

:func:`idc_control.situation.build_situation` + :func:`idc_control.encoder.encode` define the observation
(the training encoder, numpy or torch, batched). Called on one ego state they are ~100 small numpy
operations (~0.25 ms, most of it call overhead). :class:`CandidateObserver` computes the same numbers in
one compiled call (microseconds): the slots, the path projection and the preview of every candidate, the
scaled observations (K, D). It is a second implementation of the same semantics, only for the tracker;
training keeps using ``encode``, and the tests prove the two equal (to 1e-9) on random and recorded states.

The shield's vehicle selection (:func:`idc_control.situation.nearby_vehicles`) and the path segment update
(:func:`idc_planning.path.advance_segment`) are compiled here too, tested equal in the same way.

Conventions: ego ``[p_x, p_y, v_lon, v_lat, phi, omega]`` [m, m/s, rad, rad/s]; vehicles as struct of
arrays (N,) ``x, y`` [m], ``speed`` [m/s], ``heading`` [rad], ``route`` (scenario route index, -1 unknown);
slots (M, 4) ``[x, y, v, phi]``; path table (K, N-1, 10) as :class:`idc_planning.path.PathArrays.table`.
"""

from __future__ import annotations

import functools
import math
from typing import Mapping

import numba as nb
import numpy as np

from idc_planning.path import PathArrays

from .situation import TaskContext, VehicleArrays
from .right_of_way import YieldZone, place_yield_wall, yield_conflict

#: ``x, y, speed, heading`` (N,) float64 and ``route`` (N,) int64 of the other vehicles (:func:`vehicle_fields`)
VehicleFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

#: light state of the ego's signal group -> code the kernel reads (anything else: no red-light vehicles)
LIGHT_CODE = {"red": 0, "yellow": 1, "green": 2}  # any other value reads as red (0)


@nb.njit(cache=True)
def _wrap(a):
    """``idc_planning.scenario.wrap_angle`` for one float [rad] -> (-pi, pi]."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


@nb.njit(cache=True)
def advance_segments(px, py, segment, table, iterations, max_step):
    """:func:`~idc_planning.path.advance_segment` of one point (px, py) [m] on every path, in place on
    ``segment`` (K,) int64: walk ``iterations`` times by the segment lengths the point lies ahead."""
    n_seg = table.shape[1]
    for k in range(table.shape[0]):
        seg = segment[k]
        for _ in range(iterations):
            row = table[k, seg]
            along = ((px - row[0]) * row[2] + (py - row[1]) * row[3]) / row[4]
            step = min(max(math.floor(along), -max_step), max_step)
            seg = min(max(seg + int(step), 0), n_seg - 1)
        segment[k] = seg


@nb.njit(cache=True)
def red_wall_active(ego, d_out, stop_line, half_length, yellow_decel, light):
    """:func:`idc_control.right_of_way.red_wall_active` with the light as a code (0 red, 1 yellow, 2 green; any
    other: red)."""
    front_gap = (ego[0] * d_out[0] + ego[1] * d_out[1]) - stop_line - half_length
    if front_gap < -0.5:
        return False
    if light == 2:
        return False
    if light == 1:
        v = max(ego[2], 0.0)
        return front_gap >= v * v / (2.0 * yellow_decel)
    return True  # red, or any other code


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
    """The slots of :func:`idc_control.situation.build_situation` into ``out`` (M, 4).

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


@nb.njit(cache=True)
def observation_head(ego, slots, ego_frame, placeholder_xy, empty_row, empty_radius, head):
    """The candidate-independent start of the observation, unscaled, into ``head``: the ego's features and the
    slots (M, 4), in the map frame (``[v_lon, v_lat, omega, x, y, phi]``, slots as they are) or in the ego's
    (``[v_lon, v_lat, omega, phi]``, slots as :func:`idc_control.encoder.slots_in_ego_frame`)."""
    if not ego_frame:
        head[0], head[1], head[2], head[3], head[4], head[5] = ego[2], ego[3], ego[5], ego[0], ego[1], ego[4]
        for j in range(slots.shape[0]):
            for f in range(4):
                head[6 + 4 * j + f] = slots[j, f]
        return
    head[0], head[1], head[2], head[3] = ego[2], ego[3], ego[5], ego[4]
    c, sn = math.cos(ego[4]), math.sin(ego[4])
    r2 = empty_radius * empty_radius
    for j in range(slots.shape[0]):
        o = 4 + 4 * j
        ex, ey = slots[j, 0] - placeholder_xy[j, 0], slots[j, 1] - placeholder_xy[j, 1]
        if ex * ex + ey * ey < r2:
            for f in range(4):
                head[o + f] = empty_row[f]
        else:
            dx, dy = slots[j, 0] - ego[0], slots[j, 1] - ego[1]
            head[o], head[o + 1] = c * dx + sn * dy, c * dy - sn * dx
            head[o + 2], head[o + 3] = slots[j, 2], _wrap(slots[j, 3] - ego[4])


@nb.njit(cache=True)
def encode_candidates(ego, head, table, heading, s, segment, preview_m, scale, out):
    """:func:`idc_control.encoder.encode` of one ego with its :func:`observation_head` on every candidate k
    at ``segment[k]``, into ``out`` (K, D): ``[head, delta_p, delta_phi, delta_v, previews] * scale``."""
    n_points = heading.shape[1]
    r0 = head.shape[0]
    for k in range(table.shape[0]):
        o = out[k]
        o[:r0] = head
        row = table[k, segment[k]]
        rx, ry = ego[0] - row[0], ego[1] - row[1]
        along = rx * row[2] + ry * row[3]
        lateral = row[2] * ry - row[3] * rx
        t = min(max(along / row[4], 0.0), 1.0)
        path_heading = _wrap(row[6] + t * (row[7] - row[6]))
        speed = row[8] + t * (row[9] - row[8])
        o[r0], o[r0 + 1], o[r0 + 2] = lateral, _wrap(ego[4] - path_heading), ego[2] - speed
        ds = s[k, 1] - s[k, 0]
        for p in range(preview_m.shape[0]):
            ahead = min(max(segment[k] + int(np.rint(preview_m[p] / ds)), 0), n_points - 1)
            o[r0 + 3 + p] = _wrap(heading[k, ahead] - ego[4])
        for d in range(o.shape[0]):
            o[d] *= scale[d]


@nb.njit(cache=True)
def nearby_slots(
    ego, x, y, speed, heading, route, route_curvature, radius_m, follower_lateral_m, cos_cone, out, curvature, source
):
    """:func:`idc_control.situation.nearby_vehicles` into ``out`` (>= N, 4) and ``curvature`` (>= N,), the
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


@nb.njit(cache=True)
def all_valid(x, y, speed, heading, route, n_routes, max_distance):
    """Whether every vehicle is as :mod:`idc_control.inputs` wants it: finite, within ``max_distance`` [m] of the
    origin, below its speed limit, heading in (-pi, pi], route in [-1, ``n_routes``) (the allocation-free fast
    path; where it fails, :func:`idc_control.inputs.clean_vehicles` reads the fields)."""
    for i in range(x.shape[0]):
        if not (math.isfinite(x[i]) and math.isfinite(y[i]) and math.isfinite(heading[i]) and math.isfinite(speed[i])):
            return False
        if abs(x[i]) > max_distance or abs(y[i]) > max_distance or abs(speed[i]) > 100.0:
            return False
        if heading[i] <= -math.pi or heading[i] > math.pi or route[i] < -1 or route[i] >= n_routes:
            return False
    return True


@nb.njit(cache=True)
def first_overlap(ego, x, y, heading, offset, distance):
    """Index of the first vehicle whose circles (two per vehicle, ``offset`` [m] fore and aft of the centre on
    its heading, as the constraints place them) come closer than ``distance`` [m] to the ego's; -1 if none."""
    ce, se = math.cos(ego[4]), math.sin(ego[4])
    for m in range(x.shape[0]):
        co, so = math.cos(heading[m]), math.sin(heading[m])
        for i in (-1.0, 1.0):
            ex, ey = ego[0] + i * offset * ce, ego[1] + i * offset * se
            for j in (-1.0, 1.0):
                dx, dy = x[m] + j * offset * co - ex, y[m] + j * offset * so - ey
                if dx * dx + dy * dy < distance * distance:
                    return m
    return -1


def _f(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def vehicle_fields(v: VehicleArrays) -> VehicleFields:
    """``x, y, speed, heading`` (float64) and ``route`` (int64) of ``v`` as the kernels take them."""
    route = np.asarray(v.route)
    if route.dtype.kind == "f":  # a non-finite route index is "unknown" (-1); idc_control.inputs counts it
        route = np.where(np.isfinite(route), route, -1.0)
    return _f(v.x), _f(v.y), _f(v.speed), _f(v.heading), np.ascontiguousarray(route, dtype=np.int64)


class CandidateObserver:
    """Observations (K, D) of one ego state on every candidate path: ``build_situation`` + ``encode``
    compiled. Built once per task context and candidate set."""

    def __init__(self, ctx: TaskContext, arrays: PathArrays) -> None:
        warm_up()
        s, rt, slots = ctx.settings, ctx.route_table, ctx.slots
        self.ctx = ctx
        self.table, self._heading, self._s = _f(arrays.table), _f(arrays.heading), _f(arrays.s)
        m = ctx.layout.n_slots
        self._placeholder = np.zeros((m, 4))
        self._placeholder[:, :2], self._placeholder[:, 3] = slots.placeholder_xy, slots.placeholder_phi
        red = np.zeros((len(ctx.red_lanes), 4))
        for j, lane in enumerate(ctx.red_lanes):
            c = lane.end + lane.direction * (0.5 * ctx.vehicle.length)
            red[j] = (c[0], c[1], 0.0, lane.heading)
        self._red = red
        self._route = (
            _f(rt.d_in),
            _f(rt.stop_in),
            _f(rt.d_out),
            _f(rt.stop_out),
            np.ascontiguousarray(rt.group, dtype=np.int64),
            np.ascontiguousarray(rt.count, dtype=np.int64),
            np.ascontiguousarray(rt.offset, dtype=np.int64),
        )
        self._area = (
            float(s.relevant_before_m),
            float(s.relevant_after_m),
            bool(s.own_route_leaders_only),
            int(ctx.route.index),
        )
        self._wall = (
            _f(ctx.entry_lane.direction * -1.0),
            float(ctx.entry_arm.stop_line_m),
            0.5 * float(ctx.vehicle.length),
            float(s.yellow_decel_mps2),
        )
        self._preview, self._scale = _f(s.preview_m), _f(ctx.layout.scale)
        self._frame = (
            s.frame == "ego",
            _f(slots.placeholder_xy),
            _f(ctx.empty_slot_ego_frame),
            float(ctx.empty_slot_radius_m),
        )
        self._head = np.empty(ctx.layout.dim - 3 - len(s.preview_m))
        self._arrays = arrays
        self._yields = bool(ctx.yield_walls)  # see right_of_way.yield_wall (not compiled)
        self.wall: np.ndarray | None = None  # the last call's yield wall (4,), if any
        self.zone: YieldZone | None = None  # ... and the zone it holds the ego before
        self.slots = np.empty((m, 4))  # the last call's slots
        self.curvature = slots.curvature.copy()  # (M,) per slot [1/m], fixed

    def red_active(self, ego: np.ndarray, lights: Mapping[str, str]) -> bool:
        """Whether the red-light vehicles stand on the stop line (a missing or unknown light state counts as red)."""
        code = LIGHT_CODE.get(lights.get(self.ctx.signal_group, "red"), 0)
        return bool(self._red.shape[0]) and red_wall_active(ego, *self._wall, code)

    def __call__(
        self, ego: np.ndarray, fields: VehicleFields, lights: Mapping[str, str], segment: np.ndarray
    ) -> np.ndarray:
        """Observations (K, D) of ``ego`` (6,) float64 with vehicles ``fields`` (:func:`vehicle_fields`) on
        every candidate k at its nearest ``segment[k]`` (int64); the slots are left in :attr:`slots`."""
        red = self.red_active(ego, lights)
        self.wall, self.zone = None, None
        fill_slots(ego, *fields, *self._route, *self._area, self._placeholder, self._red, red, self.slots)
        if self._yields and not red:
            x, y, speed, heading, route = fields
            self.zone = yield_conflict(
                self.ctx, ego, VehicleArrays(x, y, heading, speed, route), lights, self._arrays, segment
            )
            if self.zone is not None:
                self.wall = self.zone.wall
                place_yield_wall(self.ctx, ego, self.slots, self.wall)
        else:
            self.zone = None
        out = np.empty((self.table.shape[0], self._scale.shape[0]))
        observation_head(ego, self.slots, *self._frame, self._head)
        encode_candidates(ego, self._head, self.table, self._heading, self._s, segment, self._preview, self._scale, out)
        return out


@functools.cache
def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel once per process."""
    ego = np.array([0.0, -30.0, 5.0, 0.0, math.pi / 2, 0.0])
    f = np.array([1.0, 2.0])
    r = np.array([0, -1], dtype=np.int64)
    i1 = np.zeros(1, dtype=np.int64)
    table = np.zeros((1, 3, 10))
    table[..., 2], table[..., 4] = 1.0, 1.0
    seg = np.zeros(1, dtype=np.int64)
    advance_segments(0.0, 0.0, seg, table, 2, 400)
    red_wall_active(ego, np.array([0.0, -1.0]), 25.0, 2.4, 3.0, 0)
    slots = np.zeros((2, 4))
    fill_slots(
        ego,
        f,
        f,
        f,
        f,
        r,
        np.zeros((1, 2)),
        np.zeros(1),
        np.zeros((1, 2)),
        np.zeros(1),
        i1,
        np.ones(1, dtype=np.int64),
        i1,
        40.0,
        20.0,
        False,
        0,
        np.zeros((2, 4)),
        np.zeros((1, 4)),
        True,
        slots,
    )
    for ego_frame in (False, True):
        head = np.zeros(6 + 8)
        observation_head(ego, slots, ego_frame, np.zeros((2, 2)), np.zeros(4), 15.0, head)
        encode_candidates(
            ego,
            head,
            table,
            np.zeros((1, 4)),
            np.arange(4.0)[None],
            seg,
            np.array([5.0]),
            np.ones(6 + 8 + 4),
            np.empty((1, 18)),
        )
    nearby_slots(
        ego, f, f, f, f, r, np.zeros(1), 30.0, 1.5, 0.7, np.empty((2, 4)), np.empty(2), np.empty(2, dtype=np.int64)
    )
    all_valid(f, f, f, f, r, 1, 2000.0)
    first_overlap(np.zeros(6), f, f, f, 1.4, 2.5)
