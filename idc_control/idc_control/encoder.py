"""The observation the networks see (seed paper Sec. V.B.2): :func:`encode` (numpy or torch, batched) turns a
:class:`~idc_control.situation.Situation` into the scaled observation ``s = [ego, others, ref, preview]``, laid
out as :class:`~idc_control.situation.ObservationLayout` names it; :func:`ref_errors` is the path query it and
the MPC share; :func:`slots_in_ego_frame` the ego-frame slots.

The tracker's compiled twin: :class:`CandidateObserver` computes the observation of one ego state on every
candidate path in one compiled (numba) call, microseconds where ``build_situation`` + ``encode`` on one state
are ~100 small numpy operations (~0.25 ms, most of it call overhead): the slots
(:func:`idc_control.situation.fill_slots`), the segment walk (:func:`advance_segments`), the path projection and
the preview (:func:`encode_candidates`). Training keeps using :func:`encode`; the tests prove the two equal (to
1e-9) on random and recorded states.

Conventions of the kernels: ego ``[p_x, p_y, v_lon, v_lat, phi, omega]`` [m, m/s, rad, rad/s]; vehicles as
:data:`~idc_control.situation.VehicleFields`; slots (M, 4) ``[x, y, v, phi]``; path table (K, N-1, 10) as
:class:`idc_planning.path.PathArrays.table`.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any, Mapping

import numba as nb
import numpy as np

from idc_planning.path import PathArrays, array_module, project
from idc_planning.scenario import wrap_angle

from .constraints import first_overlap
from .inputs import all_valid
from .right_of_way import LIGHT_CODE, YieldZone, place_yield_wall, red_wall_active_kernel, yield_conflict
from .situation import EGO_FEATURES, VehicleArrays, VehicleFields, contiguous_f64, fill_slots, nearby_slots

if TYPE_CHECKING:
    from .situation import Situation, TaskContext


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
    preview = [
        wrap_angle(_gather_heading_ahead(arrays, sit.path_index, sit.segment, d) - ego[..., 4])
        for d in ctx.settings.preview_m
    ]
    parts = [ego_feat, others, xp.stack([dp, dphi, dv] + preview, -1)]
    obs = xp.concatenate(parts, -1) if xp is np else xp.cat(parts, -1)
    return obs * (ctx.layout.scale if xp is np else _as_tensor(ctx.layout.scale, obs))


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
    empty = (off[..., 0] ** 2 + off[..., 1] ** 2 < ctx.empty_slot_radius_m**2)[..., None]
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


@nb.njit(cache=True)
def _wrap(a):
    """``idc_planning.scenario.wrap_angle`` for one float [rad] -> (-pi, pi]."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


@nb.njit(cache=True)
def advance_segments(px, py, segment, table, iterations, max_step):
    """:func:`idc_planning.path.advance_segment` of one point, compiled, (px, py) [m] on every path, in place on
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
def observation_head(ego, slots, ego_frame, placeholder_xy, empty_row, empty_radius, head):
    """The candidate-independent start of the observation, unscaled, into ``head``: the ego's features and the
    slots (M, 4), in the map frame (``[v_lon, v_lat, omega, x, y, phi]``, slots as they are) or in the ego's
    (``[v_lon, v_lat, omega, phi]``, slots as :func:`slots_in_ego_frame`)."""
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
    """:func:`encode` of one ego with its :func:`observation_head` on every candidate k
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


class CandidateObserver:
    """Observations (K, D) of one ego state on every candidate path: ``build_situation`` + ``encode``
    compiled. Built once per task context and candidate set."""

    def __init__(self, ctx: TaskContext, arrays: PathArrays) -> None:
        warm_up()
        s, rt, slots = ctx.settings, ctx.route_table, ctx.slots
        self.ctx = ctx
        self.table, self._heading, self._s = (
            contiguous_f64(arrays.table),
            contiguous_f64(arrays.heading),
            contiguous_f64(arrays.s),
        )
        m = ctx.layout.n_slots
        self._placeholder = np.zeros((m, 4))
        self._placeholder[:, :2], self._placeholder[:, 3] = slots.placeholder_xy, slots.placeholder_phi
        red = np.zeros((len(ctx.red_lanes), 4))
        for j, lane in enumerate(ctx.red_lanes):
            c = lane.end + lane.direction * (0.5 * ctx.vehicle.length)
            red[j] = (c[0], c[1], 0.0, lane.heading)
        self._red = red
        self._route = (
            contiguous_f64(rt.d_in),
            contiguous_f64(rt.stop_in),
            contiguous_f64(rt.d_out),
            contiguous_f64(rt.stop_out),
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
            contiguous_f64(ctx.entry_lane.direction * -1.0),
            float(ctx.entry_arm.stop_line_m),
            0.5 * float(ctx.vehicle.length),
            float(s.yellow_decel_mps2),
        )
        self._preview, self._scale = contiguous_f64(s.preview_m), contiguous_f64(ctx.layout.scale)
        self._frame = (
            s.frame == "ego",
            contiguous_f64(slots.placeholder_xy),
            contiguous_f64(ctx.empty_slot_ego_frame),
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
        return bool(self._red.shape[0]) and red_wall_active_kernel(ego, *self._wall, code)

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
    """Compile (or load from numba's cache) once per process every kernel of the tracker's observation and input
    checks."""
    ego = np.array([0.0, -30.0, 5.0, 0.0, math.pi / 2, 0.0])
    f = np.array([1.0, 2.0])
    r = np.array([0, -1], dtype=np.int64)
    i1 = np.zeros(1, dtype=np.int64)
    table = np.zeros((1, 3, 10))
    table[..., 2], table[..., 4] = 1.0, 1.0
    seg = np.zeros(1, dtype=np.int64)
    advance_segments(0.0, 0.0, seg, table, 2, 400)
    red_wall_active_kernel(ego, np.array([0.0, -1.0]), 25.0, 2.4, 3.0, 0)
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
