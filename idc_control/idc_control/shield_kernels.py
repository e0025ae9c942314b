"""Compiled (numba) inner loops of the safety shield: horizon roll-out, the nonlinear safety check and the
linearization that fills the QP, for one ego state at 10 Hz.

The shield's numpy version of these loops was ~150 small array operations per cycle (1-3 ms on the car's
class of CPU, most of it call overhead); compiled they take microseconds. The ego model is not written
again: :func:`idc_control.vehicle.ego_step_terms` itself is compiled here, with scalar ``cos``/``sin``.

Conventions (as in :mod:`idc_control.shield`): states (n+1, 6) ``[p_x, p_y, v_lon, v_lat, phi, omega]``,
controls (n, 2) ``[delta, a]``, others' predicted slots (n+1, M, 4) ``[p_x, p_y, v, phi]``, every vehicle two
circles at +- ``offset`` [m] on its heading axis. Road arms as arrays: outward directions (2, 2), line
distances (2,), lateral ranges (2, 2) and lateral-axis signs (2,) of entry and exit (``RoadBounds.arms()``).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numba as nb
import numpy as np

from .constraints import pair_distances, road_excess
from .prediction import predict_others
from .vehicle import VehicleParams, ego_step_terms


class ModelParams(NamedTuple):
    """The parameters :func:`ego_step_terms` reads, in a form numba compiles."""

    mass: float
    i_z: float
    k_f: float
    k_r: float
    l_f: float
    l_r: float

    @classmethod
    def of(cls, p: VehicleParams) -> "ModelParams":
        return cls(p.mass, p.i_z, p.k_f, p.k_r, p.l_f, p.l_r)


@nb.njit(cache=True)
def _cos(x):
    return math.cos(x)


@nb.njit(cache=True)
def _sin(x):
    return math.sin(x)


_terms = nb.njit(cache=True)(ego_step_terms)


@nb.njit(cache=True)
def rollout(x0, u_seq, p, dt, out):
    """Ego states (n+1, 6) into ``out`` under controls ``u_seq`` (n, 2); speeds kept >= 0 (as ``ego_step``)."""
    px, py, v, vy, phi, w = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5]
    out[0, 0], out[0, 1], out[0, 2], out[0, 3], out[0, 4], out[0, 5] = px, py, v, vy, phi, w
    for k in range(u_seq.shape[0]):
        px, py, v, vy, phi, w = _terms(px, py, v, vy, phi, w, u_seq[k, 0], u_seq[k, 1], p, dt, _cos, _sin)
        if v < 0.0:
            v = 0.0
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2] = px, py, v
        out[k + 1, 3], out[k + 1, 4], out[k + 1, 5] = vy, phi, w


@nb.njit(cache=True)
def required_distances(x0, others_now, distance, offset, out):
    """Per circle pair: ``distance``, or the present distance (less 1 mm) where the pair is closer already."""
    pair_distances(x0, others_now, offset, out)
    for m in range(out.shape[0]):
        for i in range(2):
            for j in range(2):
                out[m, i, j] = min(distance, out[m, i, j] - 1e-3)


@nb.njit(cache=True)
def is_safe(states, others_pred, limit, offset, dirs, stops, ranges, signs, margin, work):
    """(safe, smallest circle distance) of ``states`` (n+1, 6) at steps 1..n; ``work`` is (M, 2, 2) scratch."""
    dmin = math.inf
    safe = True
    n = states.shape[0] - 1
    for k in range(1, n + 1):
        pair_distances(states[k], others_pred[k], offset, work)
        for m in range(work.shape[0]):
            for i in range(2):
                for j in range(2):
                    d = work[m, i, j]
                    if d < dmin:
                        dmin = d
                    if d < limit[m, i, j] - 1e-9:
                        safe = False
    if not safe:
        return False, dmin
    for k in range(1, n + 1):
        if road_excess(states[k], offset, dirs, stops, ranges, signs, margin) > 1e-9:
            return False, dmin
    return True, dmin


@nb.njit(cache=True)
def rollout_is_safe(x0, u_seq, others_pred, limit, p, dt, offset, dirs, stops, ranges, signs, margin, work, states):
    """:func:`rollout` of ``u_seq`` into ``states`` (n+1, 6), then :func:`is_safe` of it: (safe, dmin)."""
    rollout(x0, u_seq, p, dt, states)
    return is_safe(states, others_pred, limit, offset, dirs, stops, ranges, signs, margin, work)


MERGE_SAMPLES = 6  # points on a merging car's path between braking now and driving on (stopping_tail_safe)
CROSSING_COS = -0.1  # cos of the largest heading difference of a car that crosses rather than comes towards the ego
#: ... for a car that no yield wall gives way to: only a car within about 30 degrees of head-on counts as
#: oncoming (it keeps to its own lane); one that comes in from the side (a red-light runner) is checked
SIDE_CROSSING_COS = -0.87
#: a car that drives on counts as beside the ego, not behind it, up to this far behind its centre [m] (a car
#: length): one alongside that merges into the ego's path meets the ego's side when the ego stops
ALONGSIDE_M = 4.8


@nb.njit(cache=True)
def _braked_travel(v, decel, t):
    """Distance [m] covered in ``t`` [s] from speed ``v`` [m/s] braking at ``decel`` [m/s^2] to a stop (constant
    speed where ``decel`` <= 0)."""
    if decel <= 0.0:
        return v * t
    t_stop = v / decel
    return v * t - 0.5 * decel * t * t if t < t_stop else 0.5 * v * t_stop


@nb.njit(cache=True)
def _closer_than(x, others, selected, limit, offset, work):
    """Whether any ``selected`` (M,) vehicle of ``others`` (M, 4) has a circle pair closer to the ego state ``x``
    than ``limit`` (M, 2, 2); ``work`` (M, 2, 2) is scratch."""
    pair_distances(x, others, offset, work)
    for m in range(others.shape[0]):
        if selected[m]:
            for i in range(2):
                for j in range(2):
                    if work[m, i, j] < limit[m, i, j] - 1e-9:
                        return True
    return False


@nb.njit(cache=True)
def _nearest_point(xy, x, y, start):
    """Index of the point of ``xy`` (N, 2) nearest to (x, y), searched from ``start`` (-1: all points)."""
    n = xy.shape[0]
    if start < 0:
        best, best_d = 0, math.inf
        for i in range(n):
            d = (xy[i, 0] - x) ** 2 + (xy[i, 1] - y) ** 2
            if d < best_d:
                best, best_d = i, d
        return best
    i = start
    d = (xy[i, 0] - x) ** 2 + (xy[i, 1] - y) ** 2
    while i + 1 < n:
        d_next = (xy[i + 1, 0] - x) ** 2 + (xy[i + 1, 1] - y) ** 2
        if d_next > d:
            break
        i, d = i + 1, d_next
    return i


@nb.njit(cache=True)
def pursuit_delta(v, curvature, lateral, d_phi, wheelbase, lookahead_s, min_lookahead):
    """Compiled twin of :func:`idc_control.lateral_governor.pursuit_steering` (tested equal): the front-wheel
    angle [rad] of the pure-pursuit arc to the path point ``lookahead_s`` ahead at speed ``v``."""
    ld = max(v * lookahead_s, min_lookahead)
    target = -(lateral + ld * math.sin(d_phi))
    return math.atan(wheelbase * (curvature + 2.0 * target / (ld * ld)))


@nb.njit(cache=True)
def stop_rollout(x0, u_end, p, dt, a_brake, reaction_steps, stop_path, out):
    """The controlled stop from ``x0`` into ``out`` (steps+1, 6): ``u_end`` (2,) kept for ``reaction_steps``,
    then ``a_brake`` [m/s^2]. ``stop_path`` = (xy (N, 2), heading (N,), curvature (N,), [wheelbase, lookahead_s,
    min_lookahead_m, delta_max]) with N >= 2: the wheels follow that path by pure pursuit (the arc to the path
    point ``lookahead_s`` ahead at the present speed, as the tracker's path-keeping stop steers,
    :func:`~idc_control.lateral_governor.pursuit_steering`); with N < 2 they stay at ``u_end[0]``."""
    xy, heading, curv, geo = stop_path
    follow = xy.shape[0] >= 2
    wheelbase, lookahead_s, min_lookahead, delta_max = geo[0], geo[1], geo[2], geo[3]
    px, py, v, vy, phi, w = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5]
    out[0, 0], out[0, 1], out[0, 2], out[0, 3], out[0, 4], out[0, 5] = px, py, v, vy, phi, w
    i = _nearest_point(xy, px, py, -1) if follow else 0
    for k in range(out.shape[0] - 1):
        delta, a = u_end[0], u_end[1]
        if k >= reaction_steps:
            a = a_brake
            if follow:
                i = _nearest_point(xy, px, py, i)
                c, s = math.cos(heading[i]), math.sin(heading[i])
                lateral = -s * (px - xy[i, 0]) + c * (py - xy[i, 1])  # > 0: left of the path
                d_phi = phi - heading[i]
                d_phi = math.atan2(math.sin(d_phi), math.cos(d_phi))
                delta = pursuit_delta(
                    v, curv[min(i, curv.shape[0] - 1)], lateral, d_phi, wheelbase, lookahead_s, min_lookahead
                )
                delta = min(max(delta, -delta_max), delta_max)
        px, py, v, vy, phi, w = _terms(px, py, v, vy, phi, w, delta, a, p, dt, _cos, _sin)
        if v < 0.0:
            v = 0.0
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2] = px, py, v
        out[k + 1, 3], out[k + 1, 4], out[k + 1, 5] = vy, phi, w


#: ``stop_path`` of a stop that holds its wheel angle (:func:`stop_rollout`)
NO_STOP_PATH = (np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(4))


@nb.njit(cache=True)
def stopping_tail_safe(
    x_end,
    u_end,
    others_now,
    t_end,
    limit,
    p,
    dt,
    a_brake,
    offset,
    max_steps,
    reaction_steps,
    lateral_m,
    cos_cone,
    standing_mps,
    others_decel,
    others_on,
    n_end,
    merging_brake,
    stop_path,
    cos_crossing,
    after_stop,
):
    """Whether the ego can still brake to a standstill from ``x_end`` (the horizon's last state, ``t_end`` [s]
    from now) without coming closer than ``limit`` (M, 2, 2) to any vehicle in or across its path: the terminal
    stopping condition.

    The ego keeps its last command ``u_end`` (2,) for ``reaction_steps`` steps of ``dt`` [s] (the reaction time),
    then brakes at ``a_brake`` [m/s^2] steering as :func:`stop_rollout` says (along ``stop_path``, or the wheels
    held at ``u_end[0]``), for at most ``max_steps`` steps in all. The others (``others_now`` (M, 4), now) brake
    from now at ``others_decel`` [m/s^2] (> 0) to a stop on their heading, or drive on at constant speed
    (``others_decel`` <= 0). Checked are those ahead of the ego at ``t_end``:
    leaders (within ``lateral_m`` [m] of its axis and heading within the cone ``cos_cone``) and
    every vehicle slower than ``standing_mps`` [m/s] whatever its heading (a car standing across the path, a
    virtual wall). This is the safe longitudinal distance of Shalev-Shwartz et al. (RSS, 2017) with the
    leader's braking ``others_decel`` and the follower's response time and braking ``a_brake``, evaluated on the
    ego's nonlinear model instead of a point mass.

    A driver who does not brake is the other hypothesis: ``others_on`` (K, M, 4) is F_pred continued (constant
    speed, turning in the junction) from now, step ``n_end`` being the horizon's end; every moving vehicle ahead
    that does not come towards the ego (the cosine of its heading difference to the ego's above
    ``cos_crossing[m]`` (M,), at any lateral offset: a car merging into or crossing its path, not oncoming
    traffic, :data:`CROSSING_COS` or :data:`SIDE_CROSSING_COS`; ahead or beside the ego, up to
    :data:`ALONGSIDE_M` behind its centre: one alongside that merges into its path meets its side) must not come
    closer than ``limit`` under it either,
    over the steps ``others_on`` covers until the ego stands (a car that drives on into a standing ego is not checked
    after that: the condition is about the ego's own stop, and checking it would stop the ego for every car
    that will cross its path), except a car flagged in ``after_stop`` (M,) (one that goes on against its red
    light, :func:`idc_control.right_of_way.crossing_on_red`): the standing ego must stay out of its path for as
    long as ``others_on`` covers. With ``merging_brake`` such a car may also start braking at ``others_decel`` at
    any time from now on, along the same predicted path: at each step it is anywhere on that path between where
    braking from now and driving on would bring it (``MERGE_SAMPLES`` points): a car that merges into the ego's
    lane ahead and brakes there is a leader that braked, which the straight-line braking of leaders misses while
    it still turns in. The caller gives the stop's wheel angle (the controlled stop
    follows the path); the road is the horizon's concern, not checked here, since a constant angle only
    approximates a stop along a curved path and would find every turn's exit "off the road"."""
    c0, s0 = math.cos(x_end[4]), math.sin(x_end[4])
    m_count = others_now.shape[0]
    leader = np.zeros(m_count, dtype=np.bool_)
    driving_on = np.zeros(m_count, dtype=np.bool_)
    any_leader = False
    k_on = others_on.shape[0] - 1 - n_end  # tail steps the continued prediction covers
    for m in range(m_count):
        travel = _braked_travel(max(others_now[m, 2], 0.0), others_decel, t_end)
        dx = others_now[m, 0] + travel * math.cos(others_now[m, 3]) - x_end[0]
        dy = others_now[m, 1] + travel * math.sin(others_now[m, 3]) - x_end[1]
        lon, lat = c0 * dx + s0 * dy, -s0 * dx + c0 * dy
        if lon > 0.0 and (
            (abs(lat) < lateral_m and math.cos(others_now[m, 3] - x_end[4]) > cos_cone)
            or others_now[m, 2] < standing_mps
        ):
            leader[m] = True
            any_leader = True
        if k_on > 0 and others_now[m, 2] >= standing_mps:
            ex, ey = others_on[n_end, m, 0] - x_end[0], others_on[n_end, m, 1] - x_end[1]
            not_behind = c0 * ex + s0 * ey > -ALONGSIDE_M
            if not_behind and math.cos(others_on[n_end, m, 3] - x_end[4]) > cos_crossing[m]:
                driving_on[m] = True
                any_leader = True
    after = np.zeros(m_count, dtype=np.bool_)
    any_after = False
    for m in range(m_count):
        if driving_on[m] and after_stop[m]:
            after[m] = True
            any_after = True
    if not any_leader:
        return True
    states = np.empty((max_steps + 1, 6))
    stop_rollout(x_end, u_end, p, dt, a_brake, reaction_steps, stop_path, states)
    others_k = others_now.copy()
    braked_on = others_now.copy()
    f_lo = np.zeros(m_count)
    last = others_on.shape[0] - 1
    check_braked_on = merging_brake and others_decel > 0.0
    work = np.empty((m_count, 2, 2))
    for k in range(1, max_steps + 1):
        t = t_end + k * dt
        for m in range(m_count):
            travel = _braked_travel(max(others_now[m, 2], 0.0), others_decel, t)
            others_k[m, 0] = others_now[m, 0] + travel * math.cos(others_now[m, 3])
            others_k[m, 1] = others_now[m, 1] + travel * math.sin(others_now[m, 3])
            f_lo[m] = travel / (others_now[m, 2] * dt) if others_now[m, 2] > 1e-9 else 0.0
        if _closer_than(states[k], others_k, leader, limit, offset, work):
            return False
        if k <= k_on and _closer_than(states[k], others_on[n_end + k], driving_on, limit, offset, work):
            return False
        if check_braked_on:  # braking from any time on: anywhere between braked-from-now and driven-on (docstring)
            f_hi = float(n_end + k)
            for j in range(MERGE_SAMPLES):
                for m in range(m_count):
                    if driving_on[m]:
                        f = min(f_lo[m] + (f_hi - f_lo[m]) * j / (MERGE_SAMPLES - 1), float(last))
                        i = min(int(f), last - 1)
                        w = f - i
                        braked_on[m, 0] = (1.0 - w) * others_on[i, m, 0] + w * others_on[i + 1, m, 0]
                        braked_on[m, 1] = (1.0 - w) * others_on[i, m, 1] + w * others_on[i + 1, m, 1]
                        braked_on[m, 3] = others_on[i + 1, m, 3] if w > 0.5 else others_on[i, m, 3]
                if _closer_than(states[k], braked_on, driving_on, limit, offset, work):
                    return False
        if states[k, 2] <= 0.0 and k >= reaction_steps:  # stopped: the check ends here (see the docstring)
            if any_after:  # ... but for those that go on against their light
                for kk in range(k + 1, k_on + 1):
                    if _closer_than(states[k], others_on[n_end + kk], after, limit, offset, work):
                        return False
            break
    return True


@nb.njit(cache=True)
def linearize(
    x0,
    u_seq,
    states,
    others_pred,
    limit,
    p,
    dt,
    fd_step,
    offset,
    pair_radius,
    max_vehicle_rows,
    dirs,
    stops,
    ranges,
    signs,
    margin,
    u_lo,
    u_hi,
    A,
    lo,
    hi,
):
    """Fill the QP ``lo <= A U <= hi`` linearized about ``states`` (the roll-out of ``u_seq``).

    Rows: the 2n control bounds, then the ``max_vehicle_rows`` closest circle pairs (closer than
    ``pair_radius``) over the horizon as ``d + grad d . (U - U_bar) >= limit``, then per step and ego circle
    the lateral road coordinate within the arm's range less ``margin``; unused rows are free. Sensitivities
    d state / d U by forward differences of the compiled roll-out (step ``fd_step``); ``states`` must be the
    roll-out of ``u_seq`` from ``x0`` (a perturbation of step k is rolled out from ``states[k]``).
    """
    n = u_seq.shape[0]
    n_u = 2 * n
    M = others_pred.shape[1]
    A[:, :] = 0.0
    lo[:] = -math.inf
    hi[:] = math.inf
    for r in range(n_u):
        A[r, r] = 1.0
        lo[r], hi[r] = u_lo[r], u_hi[r]
    # S[k, s, j] = d state_{k+1}[s] / d U_j
    S = np.zeros((n, 6, n_u))
    pert = np.empty((n + 1, 6))
    up = u_seq.copy()
    for j in range(n_u):
        kk, cc = j // 2, j % 2
        up[kk, cc] += fd_step
        # U_j acts from step kk on: roll out from states[kk] (the same numbers a roll-out from x0 gives)
        rollout(states[kk], up[kk:], p, dt, pert[kk:])
        up[kk, cc] = u_seq[kk, cc]
        for k in range(kk, n):
            for s in range(6):
                S[k, s, j] = (pert[k + 1, s] - states[k + 1, s]) / fd_step
    u_bar = u_seq.ravel()
    # vehicle rows: every circle pair of every step, the closest first
    n_pairs = n * M * 4
    dist = np.empty(n_pairs)
    gx = np.empty(n_pairs)
    gy = np.empty(n_pairs)
    gphi = np.empty(n_pairs)
    for k in range(n):
        x = states[k + 1]
        ce, se = math.cos(x[4]) * offset, math.sin(x[4]) * offset
        for m in range(M):
            o = others_pred[k + 1, m]
            co, so = math.cos(o[3]) * offset, math.sin(o[3]) * offset
            for i in range(2):
                sx = 1.0 - 2.0 * i
                ex, ey = x[0] + sx * ce, x[1] + sx * se
                for jj in range(2):
                    sy = 1.0 - 2.0 * jj
                    dx, dy = ex - (o[0] + sy * co), ey - (o[1] + sy * so)
                    d = math.sqrt(dx * dx + dy * dy + 1e-12)
                    q = ((k * M + m) * 2 + i) * 2 + jj
                    dist[q], gx[q], gy[q] = d, dx / d, dy / d
                    # d centre / d phi = sx * offset * (-sin, cos)
                    gphi[q] = gx[q] * (-sx * se) + gy[q] * (sx * ce)
    # sort only the pairs within pair_radius (most of the n * M * 4 are far): the same rows, half the time
    near = np.empty(n_pairs, dtype=np.int64)
    n_near = 0
    for q in range(n_pairs):
        if dist[q] < pair_radius:
            near[n_near] = q
            n_near += 1
    near = near[:n_near]
    order = near[np.argsort(dist[near], kind="mergesort")]  # stable: ties (a standing pair) by step
    row = n_u
    for t in range(min(n_near, max_vehicle_rows)):
        q = order[t]
        k = q // (M * 4)
        rest = q % (M * 4)
        m, i, jj = rest // 4, (rest // 2) % 2, rest % 2
        gu = 0.0
        for j in range(n_u):
            g = gx[q] * S[k, 0, j] + gy[q] * S[k, 1, j] + gphi[q] * S[k, 4, j]
            A[row, j] = g
            gu += g * u_bar[j]
        lo[row] = limit[m, i, jj] - dist[q] + gu
        row += 1
    # road rows
    row = n_u + max_vehicle_rows
    for k in range(n):
        x = states[k + 1]
        c, s = math.cos(x[4]) * offset, math.sin(x[4]) * offset
        for i in range(2):
            sx = 1.0 - 2.0 * i
            cx, cy = x[0] + sx * c, x[1] + sx * s
            dcx, dcy = -sx * s, sx * c
            on = -1
            lat = npx = npy = 0.0
            for a in range(2):  # the exit arm wins where both apply, as in the numpy version
                if cx * dirs[a, 0] + cy * dirs[a, 1] > stops[a]:
                    on = a
                    npx, npy = -signs[a] * dirs[a, 1], signs[a] * dirs[a, 0]
                    lat = cx * npx + cy * npy
            r = row + 2 * k + i
            if on < 0:
                continue
            g_phi = dcx * npx + dcy * npy
            gu = 0.0
            for j in range(n_u):
                g = npx * S[k, 0, j] + npy * S[k, 1, j] + g_phi * S[k, 4, j]
                A[r, j] = g
                gu += g * u_bar[j]
            base = lat - gu
            lo[r] = ranges[on, 0] + margin - base
            hi[r] = ranges[on, 1] - margin - base


@functools.cache
def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel once per process, so that no control cycle pays
    for it."""
    p = ModelParams.of(VehicleParams())
    x0 = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    u = np.zeros((2, 2))
    states = np.empty((3, 6))
    rollout(x0, u, p, 0.1, states)
    predict_others(np.zeros((1, 4)), np.zeros(1), -25.0, 25.0, -25.0, 25.0, 0.1, np.empty((3, 1, 4)))
    others = np.array([[[10.0, 0.0, 1.0, 0.0]]] * 3)
    limit = np.empty((1, 2, 2))
    required_distances(x0, others[0], 3.0, 1.4, limit)
    dirs, stops = np.array([[0.0, -1.0], [1.0, 0.0]]), np.array([25.0, 25.0])
    ranges, signs = np.array([[0.0, 3.75], [0.0, 11.25]]), np.array([1.0, -1.0])
    is_safe(states, others, limit, 1.4, dirs, stops, ranges, signs, 1.0, np.empty((1, 2, 2)))
    rollout_is_safe(x0, u, others, limit, p, 0.1, 1.4, dirs, stops, ranges, signs, 1.0, np.empty((1, 2, 2)), states)
    path = (np.array([[0.0, 0.0], [0.0, 10.0]]), np.full(2, math.pi / 2), np.zeros(2), np.array([2.8, 1.0, 3.0, 0.4]))
    cos_crossing, after_stop = np.full(1, CROSSING_COS), np.zeros(1, dtype=np.bool_)
    for stop_path in (NO_STOP_PATH, path):  # both signatures: a stop that holds its angle, one along a path
        args = (limit, p, 0.1, -3.0, 1.4, 40, 2, 2.0, 0.7, 0.5, 3.0, others, 2, True, stop_path)
        stopping_tail_safe(states[-1], np.zeros(2), others[0], 0.2, *args, cos_crossing, after_stop)
    road_excess(x0, 1.4, dirs, stops, ranges, signs, 1.0)
    rows = 4 + 4 + 8
    linearize(
        x0,
        u,
        states,
        others,
        limit,
        p,
        0.1,
        1e-4,
        1.4,
        12.0,
        4,
        dirs,
        stops,
        ranges,
        signs,
        1.0,
        np.full(4, -1.0),
        np.full(4, 1.0),
        np.zeros((rows, 4)),
        np.empty(rows),
        np.empty(rows),
    )
