"""Rule-based baseline (seed paper Sec. V.C/V.D, Table IV): a search-based trajectory plus PID tracking.

Every 0.1 s cycle, :meth:`RuleBasedController.step`

1. **searches** longitudinal speed profiles along every candidate path over ``horizon_s``: ramps to
   ``speed_levels`` target speeds (0 .. the path's top speed, at ``accel_mps2`` / ``decel_mps2``) and stop
   profiles that come to rest after each of ``stop_distances_m`` (distance 0 is the full brake at
   ``a_min``). The top speed is the path's expected speed, lowered by a curve rule (``lateral_accel_mps2``).
   Each profile puts the ego on the path at the profile's arc length (the present lateral offset decays with
   ``offset_decay_s``) and is checked, all profiles, paths and time steps at once (numpy), against the
   slots of :func:`build_situation` -- the interested vehicles, predicted with F_pred
   (:func:`~idc_control.prediction.predict_horizon`), and the red-light virtual vehicles, which make the stop-line
   rule for red (and for yellow where the ego can still stop). A profile is collision-free when no circle pair
   (:func:`vehicle_distances`) comes closer than ``safe_distance_m`` during the horizon, where it stops
   braking at ``terminal_decel_mps2`` after the horizon, nor where it stops braking from its first step
   against where every other vehicle stops braking hard now (a leader's emergency stop).
2. **selects by rules**: per path the collision-free profile that gets farthest (less a small penalty on
   changing the planned acceleration, ``comfort_weight``); where nothing is collision-free, the profile
   that keeps the widest clearance. Entry rule ("keep the box clear"): before its stop line the ego may
   only pass the line if it could drive on at the top speed collision-free; otherwise it stops before the
   line. A path's cost [m] (``Decision.values``) is the distance lost in the horizon against the path
   speed, plus its extra remaining length, lateral offset, stopping inside the junction box and having
   no collision-free profile. The ego keeps its path unless another is cheaper by ``switch_hysteresis_m``
   (by default: only off a blocked path) and within ``switch_max_offset_m``; never inside the box.
   Vehicles moving away from the ego beyond ``diverging_keep_m`` give their slot to the next one.
3. **tracks with PID**: the chosen profile's speed, kept as a reference state of its own (re-synchronized
   to the measured speed when they differ by more than ``resync_mps``), is tracked by feed-forward of
   the profile's acceleration plus a PI on the speed error. The front-wheel angle is the path curvature
   feed-forward ``atan(L kappa)`` plus PID feedback on the lateral error: P and I on the lateral error,
   D through the heading error (``d(e_y)/dt = v e_phi``). The gains are placed on the kinematic error
   model ``e_y'' = -(v^2/L) k_p e_y - (v/L) k_h e_y'`` for natural frequency ``lateral_omega_rps`` and
   damping ``lateral_zeta`` at every speed (``k_p = L w^2 / v^2``, ``k_h = 2 zeta w L / v``, ``v``
   floored at ``gain_speed_min_mps``). Both integrators hold while their output saturates in the
   error's direction and are clamped (anti-windup).

The command is clipped to the actuator limits; an ego state that is non-finite or out of the envelope
(or a non-finite result) gives the tracker's controlled stop: strongest braking, the last steering held.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

from idc_control.constraints import ConstraintSettings, vehicle_distances
from idc_control.inputs import read_vehicles
from idc_control.prediction import predict_horizon
from idc_control.situation import EncoderSettings, TaskContext, VehicleArrays, build_situation
from idc_control.encoder import ref_errors
from idc_control.tracker import Decision
from idc_control.vehicle import ego_step
from idc_planning.path import Path, PathArrays, stack_paths
from idc_planning.settings import setting


@dataclass(frozen=True)
class RuleSettings:
    """Search and tracking parameters of the rule-based baseline (SI units)."""

    dt_s: float = setting(0.1, gt=0.0, doc="control period and planning step [s]")
    horizon_s: float = setting(
        7.0,
        gt=0.0,
        le=10.0,
        doc="length of the searched speed profiles [s]: long "
        "enough to cross the opposing lanes of a left turn from rest",
    )
    speed_levels: int = setting(9, ge=2, le=41, doc="target speeds of the ramps, evenly from 0 to the path speed")
    stop_distances_m: tuple[float, ...] = setting(
        (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 15.0, 20.0, 27.0, 36.0, 48.0),
        doc="stop profiles: stop after these distances [m] (0 = full brake)",
    )
    lateral_accel_mps2: float = setting(2.0, gt=0.0, doc="curve speed rule: lateral acceleration limit [m/s^2]")
    curve_preview_m: float = setting(40.0, ge=0.0, doc="curve speed rule looks this far ahead [m]")
    accel_mps2: float = setting(1.5, gt=0.0, doc="acceleration of the speed ramps (<= a_max) [m/s^2]")
    decel_mps2: float = setting(2.0, gt=0.0, doc="deceleration of the speed ramps (<= -a_min) [m/s^2]")
    terminal_decel_mps2: float = setting(
        2.5,
        gt=0.0,
        doc="where a profile ends moving, it must be able to stop at this deceleration without a conflict [m/s^2]",
    )
    others_decel_mps2: float = setting(
        4.5, gt=0.0, doc="braking check: how hard the others may brake (SUMO's decel) [m/s^2]"
    )
    safe_distance_m: float = setting(
        3.0, gt=0.0, doc="circle centre distance a profile must keep (the shield's; collision at 2.5) [m]"
    )
    closing_tolerance_m: float = setting(
        0.1, ge=0.0, doc="where already closer than safe: allowed further approach before it counts [m]"
    )
    collision_margin_m: float = setting(
        0.25, ge=0.0, doc="a plan never counts as free closer than the collision distance plus this [m]"
    )
    offset_decay_s: float = setting(1.5, gt=0.0, doc="time constant of the lateral offset in the plan [s]")
    comfort_weight: float = setting(
        1.0, ge=0.0, doc="profile choice: progress given up per m/s^2 of change in the planned acceleration [m s^2/m]"
    )
    diverging_keep_m: float = setting(10.0, ge=0.0, doc="vehicles moving away are ignored beyond this distance [m]")
    entry_speed_fraction: float = setting(
        1.0,
        ge=0.0,
        le=1.0,
        doc="entry rule: pass the stop line only if a "
        "profile keeping this fraction of the path "
        "speed is collision-free",
    )
    switch_hysteresis_m: float = setting(
        100.0, ge=0.0, doc="switch path only if cheaper by this much [m]: by default only off a blocked path"
    )
    switch_max_offset_m: float = setting(0.5, ge=0.0, doc="switch only to a path this close laterally [m]")
    length_weight: float = setting(1.0, ge=0.0, doc="path cost per metre of remaining path length [m/m]")
    offset_weight: float = setting(2.0, ge=0.0, doc="path cost per metre of lateral offset [m/m]")
    box_stop_cost_m: float = setting(
        20.0, ge=0.0, doc="path cost added when its profile stops inside the junction box [m]"
    )
    infeasible_cost_m: float = setting(1000.0, ge=0.0, doc="path cost added when no profile is collision-free [m]")
    resync_mps: float = setting(1.0, gt=0.0, doc="reference speed reset to the measured one beyond this gap [m/s]")
    speed_kp: float = setting(1.0, ge=0.0, doc="speed PI: proportional gain [1/s]")
    speed_ki: float = setting(0.3, ge=0.0, doc="speed PI: integral gain [1/s^2]")
    speed_i_max_mps2: float = setting(0.5, ge=0.0, doc="speed PI: largest integral contribution [m/s^2]")
    lateral_omega_rps: float = setting(0.8, gt=0.0, doc="lateral error loop natural frequency [rad/s]")
    lateral_zeta: float = setting(0.9, gt=0.0, doc="lateral error loop damping ratio [-]")
    gain_speed_min_mps: float = setting(2.0, gt=0.0, doc="speed floor of the gain schedule [m/s]")
    lateral_ti_s: float = setting(10.0, gt=0.0, doc="lateral integral time: I gain = k_p / this [s]")
    lateral_i_max_rad: float = setting(0.02, ge=0.0, doc="largest lateral integral contribution [rad]")
    integrate_min_speed_mps: float = setting(0.5, ge=0.0, doc="integrators hold below this speed [m/s]")
    preview_s: float = setting(0.3, ge=0.0, doc="curvature feed-forward looks this far ahead [s]")
    max_speed_mps: float = setting(25.0, gt=0.0, doc="ego speeds beyond this are out of the envelope [m/s]")
    max_distance_m: float = setting(2000.0, gt=0.0, doc="positions this far from the junction are invalid [m]")
    constraints: ConstraintSettings = setting(ConstraintSettings(), doc="circle geometry and collision distance")

    @property
    def steps(self) -> int:
        """Planning steps n of the horizon."""
        return max(1, int(round(self.horizon_s / self.dt_s)))


@dataclass
class Plan:
    """The searched profiles of all candidates, (K paths, P profiles, n+1 steps)."""

    speed: np.ndarray  # (K, P, n+1) [m/s]
    s: np.ndarray  # (K, P, n+1) arc length on the path [m]
    states: np.ndarray  # (K, P, n+1, 6) ego states along the path
    curvature: np.ndarray  # (K, P, n+1) path curvature there [1/m]
    first_conflict: np.ndarray  # (K, P) first checked step with a conflict (n+1: the terminal stop; n+2: none)
    nearest_m: np.ndarray  # (K, P) nearest circle distance over the horizon [m]
    stop_s: np.ndarray  # (K, P) arc length where the profile stops braking from its last step [m]
    stop_xy: np.ndarray  # (K, P, 2) that place [m]

    def free(self, steps: int) -> np.ndarray:
        """(K, P) collision-free profiles."""
        return self.first_conflict > steps + 1

    @property
    def progress_m(self) -> np.ndarray:
        """(K, P) distance covered in the horizon [m]."""
        return self.s[..., -1] - self.s[..., 0]


def ramp_profiles(v0: float, target: np.ndarray, t: np.ndarray, accel: float, decel: float) -> np.ndarray:
    """Speeds (..., T) [m/s] from ``v0`` to targets ``target`` (...,) at ``accel`` / ``decel``, then held."""
    up = np.minimum(v0 + accel * t, target[..., None])
    down = np.maximum(v0 - decel * t, target[..., None])
    return np.where(target[..., None] >= v0, up, down)


def stop_profiles(
    v0: float, d: np.ndarray, v_max: np.ndarray, t: np.ndarray, accel: float, decel: float, brake: float
) -> np.ndarray:
    """Speeds (K, D, T) [m/s] from ``v0`` that stop after distances ``d`` (D,) [m] on paths of speed ``v_max``
    (K,): accelerate at ``accel`` (up to the path speed, cruise), then stop at ``decel``; where ``decel``
    cannot stop within ``d``, brake at the deceleration that does (at most ``brake``)."""
    vm = np.maximum(v_max, v0)[:, None]  # (K, 1)
    dd = d[None, :]
    reach = dd >= v0 * v0 / (2.0 * decel)
    peak = np.sqrt((dd + v0 * v0 / (2.0 * accel)) / (0.5 / accel + 0.5 / decel))
    peak = np.minimum(peak, vm)
    cruise = np.maximum(dd - (peak**2 - v0 * v0) / (2.0 * accel) - peak**2 / (2.0 * decel), 0.0)
    t_up = np.where(reach, (peak - v0) / accel, 0.0)
    t_cruise = np.where(reach & (peak > 0.0), cruise / np.maximum(peak, 1e-9), 0.0)
    b = np.where(reach, decel, np.minimum(v0 * v0 / (2.0 * np.maximum(dd, 1e-9)), brake))
    peak = np.where(reach, peak, v0)
    t_up, t_cruise, b, peak = (a[..., None] for a in (t_up, t_cruise, b, peak))
    return np.where(
        t < t_up, v0 + accel * t, np.where(t < t_up + t_cruise, peak, np.maximum(peak - b * (t - t_up - t_cruise), 0.0))
    )


def speed_profiles(v0: float, v_path: np.ndarray, s: RuleSettings, a_min: float) -> np.ndarray:
    """Speeds (K, P, n+1) [m/s] of the searched profiles from ``v0`` on paths of speed ``v_path`` (K,):
    ``speed_levels`` ramps to targets evenly spaced in [0, v_path], then the stop profiles of
    ``stop_distances_m`` (distance 0 = the full brake at ``a_min``), none faster than the top ramp."""
    t = np.arange(s.steps + 1) * s.dt_s
    target = v_path[:, None] * np.linspace(0.0, 1.0, s.speed_levels)[None, :]  # (K, L)
    ramps = ramp_profiles(v0, target, t, s.accel_mps2, s.decel_mps2)
    stops = stop_profiles(v0, np.asarray(s.stop_distances_m, float), v_path, t, s.accel_mps2, s.decel_mps2, -a_min)
    # above the top speed (a curve ahead) the stop profiles slow down with the top ramp
    return np.concatenate([ramps, np.minimum(stops, ramps[:, -1:])], axis=1)


def arc_lengths(speed: np.ndarray, s0: np.ndarray, dt: float) -> np.ndarray:
    """Arc length (K, P, n+1) [m] along each profile from ``s0`` (K,), trapezoidal in the speed."""
    ds = 0.5 * (speed[..., 1:] + speed[..., :-1]) * dt
    return s0[:, None, None] + np.concatenate([np.zeros(speed.shape[:-1] + (1,)), np.cumsum(ds, -1)], -1)


def stop_points(others: np.ndarray, decel: float) -> np.ndarray:
    """Where the slots ``others`` (M, 4) come to rest braking at ``decel`` [m/s^2] from now, straight on."""
    out = others.copy()
    run = others[:, 2] ** 2 / (2.0 * decel)
    out[:, 0] += np.cos(others[:, 3]) * run
    out[:, 1] += np.sin(others[:, 3]) * run
    out[:, 2] = 0.0
    return out


def first_conflicts(
    states: np.ndarray, terminal: np.ndarray, brake: np.ndarray, others: np.ndarray, ego: np.ndarray, s: RuleSettings
):
    """First conflict (...,) and nearest distance (...,) [m] of ego plans against the predicted slots.

    ``states`` (..., n+1, 6) are the plans, ``terminal`` (..., 6) where each stops braking at
    ``terminal_decel_mps2`` from its last step, ``brake`` (..., 6) where each stops braking so from its
    first step; ``others`` (n+1, M, 4) the predicted slots. Conflicts: steps 1 .. n of the plan against the
    slots then; the braking check (step 1: the ego stopping from its first step against where every slot
    stops braking at ``others_decel_mps2`` now, a leader that brakes hard); the terminal stop (step n+1)
    against the slots at step n. The result is the first step with a conflict, n+2 where there is none.
    A slot already closer than the safe distance counts only where the plan comes closer than now by more
    than the closing tolerance, and always within ``collision_margin_m`` of the collision distance.
    """
    c = s.constraints
    now = vehicle_distances(ego, others[0], c).min(-1)  # (M,)
    limit = np.clip(now - s.closing_tolerance_m, c.collision_distance_m + s.collision_margin_m, s.safe_distance_m)
    dist = vehicle_distances(states[..., 1:, :], others[1:], c).min(-1)  # (..., n, M)
    stop = vehicle_distances(brake, stop_points(others[0], s.others_decel_mps2), c).min(-1)  # (..., M)
    end = vehicle_distances(terminal, others[-1], c).min(-1)  # (..., M)
    conflict = (dist < limit).any(-1)  # (..., n)
    conflict[..., 0] |= (stop < limit).any(-1)
    conflict = np.concatenate([conflict, (end < limit).any(-1)[..., None]], -1)  # (..., n+1)
    first = np.where(conflict.any(-1), conflict.argmax(-1) + 1, conflict.shape[-1] + 1)
    return first, dist.min((-1, -2), initial=np.inf)


def pick_profile(
    plan: Plan, allowed: np.ndarray, a_prev: float, steps: int, dt: float, comfort_weight: float
) -> np.ndarray:
    """Per path (K,) the chosen profile of ``plan``: among the collision-free profiles that the rules
    allow (``allowed`` (K, P); if none of those, among all collision-free ones) the best in progress [m]
    less ``comfort_weight`` [m s^2/m] times the change of its first acceleration from ``a_prev`` [m/s^2];
    where none is collision-free, the one that keeps the largest clearance (then the latest conflict)."""
    free = plan.free(steps)
    pool = np.where((free & allowed).any(1, keepdims=True), free & allowed, free)
    a0 = (plan.speed[..., 1] - plan.speed[..., 0]) / dt
    score = plan.progress_m - comfort_weight * np.abs(a0 - a_prev)
    best = np.argmax(np.where(pool, score, -np.inf), axis=1)
    horizon = steps + 2.0
    widest = np.argmax(np.minimum(plan.nearest_m, 1e6) + plan.first_conflict / horizon * 1e-3, axis=1)
    return np.where(free.any(1), best, widest)


class RuleBasedController:
    """The paper's rule-based baseline behind the tracker's interface (``set_candidates``, ``step``)."""

    def __init__(self, scenario, task: str, settings: RuleSettings = RuleSettings()) -> None:
        # Followers on the ego's own route are the followers' business: only its leaders fill those slots.
        self.ctx = TaskContext(scenario, task, EncoderSettings(own_route_leaders_only=True))
        self.settings = settings
        self.paths: list[Path] = []
        self.arrays: PathArrays | None = None
        self.reset()

    def reset(self) -> None:
        """A new drive: forget the path selection, the last command (a held stop angle starts from the wheels
        straight) and the tracking state, as in a fresh controller."""
        self.chosen = -1
        self.last_command = np.array([0.0, self.ctx.vehicle.a_min])
        self._reset_tracking()

    def _reset_tracking(self) -> None:
        """Forget the tracking state (reference speed, integrators)."""
        self.v_ref = math.nan  # reference speed [m/s]
        self.a_ref = 0.0  # reference acceleration of the last cycle [m/s^2]
        self.i_speed = 0.0  # integral of the speed error [m]
        self.i_lat = 0.0  # integral of the lateral error [m s]

    def set_candidates(self, paths: Sequence[Path]) -> None:
        """New candidate paths; resets the path selection and the tracking state."""
        self.paths = list(paths)
        self.arrays = stack_paths(self.paths) if self.paths else None
        entry = self.ctx.entry_lane  # arc length of its stop line on each path (the paths start on it)
        self.s_line = np.array([float(np.dot(entry.end - path.xy[0], entry.direction)) for path in self.paths])
        self.chosen = -1
        self._reset_tracking()

    # ------------------------------------------------------------------ the cycle

    def step(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> Decision:
        """One control cycle. ``ego`` = [p_x, p_y, v_lon, v_lat, phi, omega] (map frame, SI)."""
        t0 = time.perf_counter()
        ego = np.asarray(ego, dtype=float)
        s, p = self.settings, self.ctx.vehicle
        if ego.shape != (6,) or not np.all(np.isfinite(ego)):
            return self.stop(None, f"ego state invalid: {ego.ravel().tolist()}", t0)
        if np.abs(ego[:2]).max() > s.max_distance_m or not -1.0 <= ego[2] <= s.max_speed_mps:
            return self.stop(None, f"ego state out of envelope: {ego.tolist()}", t0)
        if not self.paths:
            return self.stop(ego, "no candidate paths", t0)
        k_all = np.arange(len(self.paths))
        seg = np.array([int(path.nearest_segment(ego[None, :2])[0]) for path in self.paths])
        dp, _, _, q = ref_errors(np.tile(ego, (len(k_all), 1)), self.arrays, k_all, seg)
        vehicles = self.relevant(
            ego, read_vehicles(vehicles, float(ego[4]), s.max_distance_m, len(self.ctx.route_curvature))
        )
        sit = build_situation(self.ctx, ego, vehicles, lights, self.arrays, 0, int(seg[0]))
        others = predict_horizon(sit.others, sit.curvature, self.ctx.scenario, s.steps, s.dt_s)
        others = others[:, self.within_reach(ego, others)]
        plan = self.search(ego, dp, q.s, self.speed_limits(q.s, q.speed), others)
        j = pick_profile(plan, self.entry_gate(plan, q.s), self.a_ref, s.steps, s.dt_s, s.comfort_weight)
        costs = self.path_costs(plan, j, dp, q.speed)
        switched = self.select(costs, dp, bool(self.ctx.scenario.in_junction(ego[:2])))
        k, jk = self.chosen, int(j[self.chosen])
        u, a_plan = self.track(ego, plan.speed[k, jk], self.paths[k], int(seg[k]))
        if not np.all(np.isfinite(u)):
            return self.stop(ego, "command non-finite", t0)
        cmd = np.clip(u, [-p.delta_max, p.a_min], [p.delta_max, p.a_max])
        self.last_command = cmd
        u_seq = np.stack([np.arctan(p.wheelbase * plan.curvature[k, jk, :-1]), a_plan], -1)
        u_seq[0] = cmd
        return Decision(
            cmd,
            u.copy(),
            costs,
            k,
            self.paths[k].id,
            switched,
            "disabled",
            plan.states[k, jk],
            np.clip(u_seq, [-p.delta_max, p.a_min], [p.delta_max, p.a_max]),
            time.perf_counter() - t0,
        )

    def search(self, ego: np.ndarray, dp: np.ndarray, s0: np.ndarray, v_path: np.ndarray, others: np.ndarray) -> Plan:
        """All profiles of all paths placed on their paths and checked against the predicted slots."""
        st = self.settings
        v = float(ego[2])
        v0 = self.v_ref if abs(self.v_ref - v) <= st.resync_mps else v  # NaN compares False: resync
        speed = speed_profiles(max(v0, 0.0), np.asarray(v_path, float), st, self.ctx.vehicle.a_min)
        s = arc_lengths(speed, np.asarray(s0, float), st.dt_s)
        run = speed**2 / (2.0 * st.terminal_decel_mps2)  # distance to stop from each step [m]
        # per profile: the plan's n+1 arc lengths, then where it stops from its last and from its first step
        s_all = np.concatenate([s, (s + run)[..., [-1, 1]]], -1)
        offset = dp[:, None] * np.exp(-np.arange(st.steps + 1) * st.dt_s / st.offset_decay_s)  # (K, n+1)
        offset = np.concatenate([offset, offset[:, [-1, 1]]], -1)[:, None, :]
        poses = np.stack([_poses_on(path, s_all[k], offset[k]) for k, path in enumerate(self.paths)])
        kappa = np.stack([np.interp(s[k], path.s, path.curvature) for k, path in enumerate(self.paths)])
        states = poses[..., :-2, :]
        states[..., 2] = speed
        states[..., 5] = speed * kappa
        first, nearest = first_conflicts(states, poses[..., -2, :], poses[..., -1, :], others, ego, st)
        return Plan(speed, s, states, kappa, first, nearest, s_all[..., -2], poses[..., -2, :2])

    def within_reach(self, ego: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Mask (M,) of the predicted slots ``others`` (n+1, M, 4) that come within reach of any profile:
        closer to the ego's position now than it can drive in the horizon plus the safe distance and the
        circle offsets (the far placeholders of empty slots drop out here)."""
        st, c = self.settings, self.settings.constraints
        v_max = max(float(ego[2]), float(np.max(self.arrays.speed)))
        reach = v_max * st.horizon_s + v_max**2 / (2.0 * st.terminal_decel_mps2)
        gap = np.hypot(others[..., 0] - ego[0], others[..., 1] - ego[1]).min(0)
        return gap < reach + st.safe_distance_m + 4.0 * c.circle_offset_m

    def speed_limits(self, s0: np.ndarray, v_path: np.ndarray) -> np.ndarray:
        """Top speed (K,) [m/s] of the profiles on each path: its expected speed, lowered so that the ego can
        slow down at ``decel_mps2`` to every curve ahead (within ``curve_preview_m``) in time to take it at
        ``lateral_accel_mps2``."""
        st = self.settings
        out = np.asarray(v_path, float).copy()
        for k, path in enumerate(self.paths):  # K candidates (3)
            ahead = (path.s >= s0[k]) & (path.s <= s0[k] + st.curve_preview_m)
            if not ahead.any():
                continue
            v_curve2 = st.lateral_accel_mps2 / np.maximum(np.abs(path.curvature[ahead]), 1e-6)
            out[k] = min(out[k], math.sqrt(float(np.min(v_curve2 + 2.0 * st.decel_mps2 * (path.s[ahead] - s0[k])))))
        return out

    def relevant(self, ego: np.ndarray, vehicles: VehicleArrays) -> VehicleArrays:
        """``vehicles`` with those that cannot conflict any more marked as of no route (-1), so that
        :func:`build_situation` skips them and fills its slots with the next ones: vehicles farther than
        ``diverging_keep_m`` whose distance to the ego grows (a car that has passed the ego's path and
        drives off, while the next one of its group approaches)."""
        if not len(vehicles.x):
            return vehicles
        c, s = math.cos(ego[4]), math.sin(ego[4])
        ve = np.array([ego[2] * c - ego[3] * s, ego[2] * s + ego[3] * c])
        rel = np.stack([vehicles.x - ego[0], vehicles.y - ego[1]], -1)
        vel = np.asarray(vehicles.speed)[:, None] * np.stack([np.cos(vehicles.heading), np.sin(vehicles.heading)], -1)
        far = np.hypot(rel[:, 0], rel[:, 1]) > self.settings.diverging_keep_m
        diverging = far & ((rel * (vel - ve)).sum(-1) > 0.0)
        if not diverging.any():
            return vehicles
        return replace(vehicles, route=np.where(diverging, -1, np.asarray(vehicles.route)))

    def entry_gate(self, plan: Plan, s0: np.ndarray) -> np.ndarray:
        """(K, P) the profiles the entry rule allows ("keep the box clear"): while the ego is before the stop
        line, it may drive past it only if a profile that keeps at least ``entry_speed_fraction`` of the path
        speed is collision-free; otherwise only the profiles that stop before the line."""
        st, half = self.settings, 0.5 * self.ctx.vehicle.length
        before = np.asarray(s0) + half < self.s_line  # (K,)
        stays = plan.stop_s + half <= self.s_line[:, None]  # (K, P)
        frac = np.linspace(0.0, 1.0, st.speed_levels)
        fast = np.zeros(plan.first_conflict.shape[1], dtype=bool)
        fast[: st.speed_levels] = frac >= st.entry_speed_fraction
        go = (plan.free(st.steps) & fast).any(1)  # (K,)
        return ~before[:, None] | stays | go[:, None]

    def path_costs(self, plan: Plan, j: np.ndarray, dp: np.ndarray, v_path: np.ndarray) -> np.ndarray:
        """Cost (K,) [m] of every candidate with its chosen profile ``j`` (K,); lower is better: the distance
        lost in the horizon against the path speed, the path's remaining length beyond the shortest
        (ties go to the shortest way), the lateral offset, a constant where the profile would stop inside
        the junction box (blocking it) and one where nothing is collision-free."""
        st = self.settings
        k = np.arange(len(j))
        progress = plan.progress_m[k, j]
        free = plan.free(st.steps)[k, j]
        remaining = self.arrays.s[k, self.arrays.n_points - 1] - plan.s[k, j, 0]
        in_box = self.ctx.scenario.in_junction(plan.stop_xy[k, j])
        return (
            np.asarray(v_path) * st.steps * st.dt_s
            - progress
            + st.length_weight * (remaining - remaining.min())
            + st.offset_weight * np.abs(dp)
            + np.where(in_box, st.box_stop_cost_m, 0.0)
            + np.where(free, 0.0, st.infeasible_cost_m)
        )

    def select(self, costs: np.ndarray, dp: np.ndarray, in_junction: bool) -> bool:
        """Keep the current path unless another reachable one is cheaper by the hysteresis; the path is kept
        inside the junction box (the lane is chosen before it). True if switched."""
        st = self.settings
        if not 0 <= self.chosen < len(costs):
            self.chosen = int(np.argmin(costs + np.where(np.abs(dp) <= st.switch_max_offset_m, 0.0, 1e9)))
            return False
        if in_junction:
            return False
        reachable = np.abs(dp) <= st.switch_max_offset_m
        best = int(np.argmin(np.where(reachable, costs, np.inf))) if reachable.any() else self.chosen
        if best != self.chosen and costs[best] < costs[self.chosen] - st.switch_hysteresis_m:
            self.chosen = best
            self.i_lat = 0.0
            return True
        return False

    # ------------------------------------------------------------------ PID tracking

    def track(self, ego: np.ndarray, speed: np.ndarray, path: Path, segment: int) -> tuple[np.ndarray, np.ndarray]:
        """Command [delta, a] (unclipped) tracking profile ``speed`` (n+1,) on ``path``; also the profile's
        accelerations (n,) [m/s^2]."""
        st, p = self.settings, self.ctx.vehicle
        v = float(ego[2])
        a_plan = np.diff(speed) / st.dt_s
        a = self._pi(float(speed[0]) - v, float(a_plan[0]), v, p.a_min, p.a_max)
        self.v_ref, self.a_ref = float(speed[1]), float(a_plan[0])
        delta = self._lateral(ego, path, segment, p.delta_max, p.wheelbase)
        return np.array([delta, a]), a_plan

    def _pi(self, error: float, a_ff: float, v: float, lo: float, hi: float) -> float:
        """Acceleration [m/s^2] = feed-forward + PI on the speed error [m/s], with anti-windup."""
        st = self.settings
        a = a_ff + st.speed_kp * error + st.speed_ki * self.i_speed
        if v >= st.integrate_min_speed_mps and not _saturating(a, error, lo, hi):
            self.i_speed += error * st.dt_s
        self.i_speed = _clamp_integral(self.i_speed, st.speed_ki, st.speed_i_max_mps2)
        return a

    def _lateral(self, ego: np.ndarray, path: Path, segment: int, delta_max: float, wheelbase: float) -> float:
        """Front-wheel angle [rad]: curvature feed-forward + feedback on lateral and heading error."""
        st = self.settings
        v = float(ego[2])
        dp, dphi, _, q = ref_errors(ego, path.arrays, 0, segment)
        dp, dphi = float(dp), float(dphi)
        kappa = float(np.interp(float(q.s) + max(v, 0.0) * st.preview_s, path.s, path.curvature))
        v_gain = max(v, st.gain_speed_min_mps)
        w = st.lateral_omega_rps
        k_p = wheelbase * w * w / (v_gain * v_gain)  # [rad/m]
        k_h = 2.0 * st.lateral_zeta * w * wheelbase / v_gain  # [rad/rad]
        k_i = k_p / st.lateral_ti_s  # [rad/(m s)]
        delta = math.atan(wheelbase * kappa) - k_p * dp - k_h * dphi - k_i * self.i_lat
        if v >= st.integrate_min_speed_mps and not _saturating(delta, -dp, -delta_max, delta_max):
            self.i_lat += dp * st.dt_s
        self.i_lat = _clamp_integral(self.i_lat, k_i, st.lateral_i_max_rad)
        return delta

    # ------------------------------------------------------------------ fallback

    def stop(self, ego: np.ndarray | None, reason: str, t0: float) -> Decision:
        """The controlled stop: strongest braking, steering held at the last command."""
        p, n = self.ctx.vehicle, self.settings.steps
        delta = float(np.clip(self.last_command[0], -p.delta_max, p.delta_max))
        u = np.array([delta if math.isfinite(delta) else 0.0, p.a_min])
        horizon = np.zeros((n + 1, 6))
        if ego is not None:
            horizon[0] = ego
            for i in range(n):
                horizon[i + 1] = ego_step(horizon[i], u, p, self.settings.dt_s)
        self.last_command = u
        self._reset_tracking()
        return Decision(
            u,
            u.copy(),
            np.full(len(self.paths), np.nan),
            self.chosen,
            self.paths[self.chosen].id if 0 <= self.chosen < len(self.paths) else "",
            False,
            "stop",
            horizon,
            np.tile(u, (n, 1)),
            time.perf_counter() - t0,
            reason,
        )


def _poses_on(path: Path, s: np.ndarray, offset: np.ndarray | float) -> np.ndarray:
    """States (..., 6) on ``path`` at arc lengths ``s`` (...,) [m], shifted left by ``offset`` [m]: position and
    path heading set, the other fields zero."""
    xy, heading, _ = path.at_arc_length(s)
    out = np.zeros(np.shape(s) + (6,))
    out[..., 0] = xy[..., 0] - np.sin(heading) * offset
    out[..., 1] = xy[..., 1] + np.cos(heading) * offset
    out[..., 4] = heading
    return out


def _saturating(u: float, error: float, lo: float, hi: float) -> bool:
    """Whether output ``u`` is beyond a limit that an error of this sign pushes it further into."""
    return (u >= hi and error > 0.0) or (u <= lo and error < 0.0)


def _clamp_integral(i: float, ki: float, limit: float) -> float:
    """Integral state clamped so that ``|ki * i| <= limit``."""
    if ki <= 0.0:
        return 0.0
    bound = limit / ki
    return min(max(i, -bound), bound)
