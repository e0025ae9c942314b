"""Model predictive control baseline: the OCP of the seed paper (eq. 1) per candidate path, solved with Ipopt.

This is the paper's Exp. 1 baseline and the tracker benchmark's reference. For every candidate path the
controller solves, at each time step,

    min_{u_0..u_{T-1}}  sum_{i=0}^{T-1} l(x_i, u_i)                          (cost.stage_cost)
    s.t.  x_{i+1} = F_ego(x_i, u_i)                                           (vehicle.ego_step_terms)
          others_{i+1} = F_pred(others_i)                                     (prediction.predict_step)
          |c_ego,a(x_i) - c_j,b(i)| >= D_safe      every ego/other circle pair (constraints.circles)
          margin <= lateral_arm(c_ego,a(x_i)) <= width - margin   on the entry/exit carriageway
          delta_max >= |delta|,  a_min <= a <= a_max,  v_lon >= min_speed     (VehicleParams)
          x_0 = x_t,  i = 1..T for the constraints

and follows the candidate with the lowest optimal cost (eq. 2), as the tracker's critic selection does.
The red light acts, as everywhere in the stack, through the virtual stopped vehicles that
:func:`~idc_control.situation.build_situation` puts into the slots.

Design choices
--------------
* **One NLP per candidate, built once.** The path of a candidate is constant data (casadi ``linear``
  interpolants on arc length), everything that changes per call is a parameter (initial state, predicted
  circles of the others, road-region flags) or a bound (arc-length window, slack on/off), so a call is
  only the Ipopt solve. Multiple shooting: the states x_1..x_T are decision variables tied by the
  dynamics as equality constraints (sparse, well conditioned, and a feasible path guess is easy).
* **Path reference: an arc-length decision variable per step.** The closest point of eq. (1) is not
  smooth in the state, so every step ``i`` gets a variable ``s_i``; the reference point
  ``r(s_i) = (x(s_i), y(s_i))`` and the path heading ``h(s_i)`` (unwrapped) come from casadi interpolants
  on the path's arc length, the expected speed ``v_ref(s_i)`` from linear interpolation (it is piecewise
  constant per region). Default ``path_interpolation = "bspline"``: a C2 cubic spline through the dense
  path points (0.1 m apart), which departs from the polyline that :func:`idc_planning.path.project`
  uses by O(spacing^2 * curvature) ~ 1e-5 m; ``"linear"`` is the polyline itself, but its kinks at every
  point make Ipopt's dual infeasibility jitter near the optimum (observed: max_iter hit in a junction
  state that the spline solves in 15 iterations). The equality constraint
  ``t(h(s_i)) . (p_i - r(s_i)) = 0`` makes ``r(s_i)`` the foot of the perpendicular from the ego, and the
  errors are ``delta_p = n(h) . (p_i - r)`` (positive = left, ``n = (-sin h, cos h)``),
  ``delta_phi = phi_i - h(s_i)`` and ``delta_v = v_i - v_ref(s_i)``: smooth in ``s_i`` and equal to
  :func:`~idc_control.encoder.ref_errors` on the solution to ~1e-5 (tested at 1e-4). ``s_i`` is bounded
  to a window from ``window_margin_m`` behind the ego's projection to what the ego can reach in the
  horizon, which keeps the foot the local one. The ego yaw is shifted by the multiple of 2 pi that puts
  the initial heading error in (-pi, pi], so no wrap is needed inside the OCP.
* **Others precomputed.** F_pred does not depend on the ego's controls: the slots are rolled numerically
  with :func:`~idc_control.prediction.predict_step`, and their circle centres enter as parameters.
* **Road region fixed by the initial guess.** :func:`~idc_control.constraints.road_violation` applies the
  edge bounds of an arm only where a circle is on it (``along > stop``). Which circle is on which arm at
  each step is taken from the initial guess and passed as 0/1 flags; after the solve the flags are
  recomputed on the solution and, if they changed, the OCP is solved again from that solution (at most
  ``road_region_updates`` times).
* **Soft constraints with an exact penalty.** Every vehicle constraint of (step, slot) and the road
  constraints of a step share a nonnegative slack [m] penalized by ``slack_weight * (s + s^2)``; the L1 part
  makes the soft optimum equal to the hard one whenever the hard OCP is feasible (for a large enough
  weight), and Ipopt always returns a trajectory. ``MPCResult.slack_used`` reports violations. With
  ``soft_constraints = False`` the slacks are fixed to 0 (hard constraints, same NLP).
* **Cost.** ``MPCResult.cost`` is the optimal objective including the slack penalty (what selection
  compares, so a candidate that needs to violate a constraint loses); ``tracking_cost`` is J of eq. (1)
  without it. The stage cost of x_0 is a constant and is included, so ``tracking_cost`` equals the sum of
  :func:`~idc_control.cost.stage_cost` along the returned trajectory.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, NamedTuple, Sequence

import casadi as ca
import numpy as np

from idc_planning.path import Path, PathArrays, nearest_in_window, stack_paths
from idc_planning.scenario import wrap_angle
from idc_planning.settings import setting

from .constraints import ConstraintSettings, RoadBounds, circles
from .cost import CostWeights
from .prediction import predict_horizon
from .situation import Situation, TaskContext, VehicleArrays, build_situation
from .encoder import ref_errors
from .vehicle import VehicleParams, ego_step, ego_step_terms


@dataclass(frozen=True)
class MPCSettings:
    """Horizon, solver and constraint handling of the MPC baseline."""

    horizon: int = setting(25, ge=1, le=200, doc="prediction horizon T [steps]")
    dt: float = setting(0.1, gt=0.0, le=1.0, doc="step length [s]")
    max_iter: int = setting(200, ge=1, le=10000, doc="Ipopt max_iter")
    tolerance: float = setting(1e-6, gt=0.0, le=1.0, doc="Ipopt tol (overall optimality error)")
    constr_viol_tol: float = setting(1e-8, gt=0.0, le=1.0, doc="Ipopt constr_viol_tol (dynamics, path foot)")
    print_level: int = setting(0, ge=0, le=12, doc="Ipopt print_level")
    warm_start: bool = setting(True, doc="start from the previous solution of the candidate, shifted one step")
    cold_retry: bool = setting(True, doc="if a warm-started solve fails, solve again from the path-following guess")
    brake_retry: bool = setting(
        True,
        doc="if the solution needs slack (a violation it cannot avoid), solve again "
        "from full braking along the path and keep the cheaper: the OCP is "
        "non-convex and a start that keeps the speed can end in a worse optimum",
    )
    soft_constraints: bool = setting(True, doc="vehicle and road constraints with penalized slacks (else hard)")
    slack_weight: float = setting(1e4, gt=0.0, doc="penalty per metre of slack, linear and squared [1/m, 1/m^2]")
    slack_tolerance_m: float = setting(1e-3, gt=0.0, doc="slack above this counts as a used slack [m]")
    min_speed_mps: float | None = setting(0.0, doc="lower bound on v_lon of x_1..x_T (no reversing); None = free")
    road_constraints: bool = setting(True, doc="keep the ego circles inside the entry and exit carriageways")
    road_region_updates: int = setting(1, ge=0, le=5, doc="re-solves when the road regions of the solution differ")
    window_margin_m: float = setting(5.0, ge=0.0, doc="arc-length window of s_i around the reachable range [m]")
    path_interpolation: Literal["bspline", "linear"] = setting(
        "bspline", doc="path x, y, heading over arc length: C2 cubic spline through the points, or the polyline"
    )
    acceptable_tol: float = setting(1e-4, gt=0.0, doc="Ipopt acceptable_tol (accepted after acceptable_iter)")
    acceptable_iter: int = setting(10, ge=0, doc="Ipopt acceptable_iter (0 disables acceptable termination)")


@dataclass
class MPCResult:
    """Solution of one candidate's OCP."""

    u0: np.ndarray  # (2,) first control [delta rad, a m/s^2]
    u_seq: np.ndarray  # (T, 2)
    x_seq: np.ndarray  # (T+1, 6) predicted ego states, x_seq[0] = current state
    cost: float  # optimal objective: tracking cost + slack penalty (on the slacks clipped to >= 0)
    tracking_cost: float  # J of eq. (1): sum of the stage costs of x_0..x_{T-1}
    success: bool
    status: str  # Ipopt return status
    solve_time_s: float  # wall time of the solve(s) of this call
    slack_used: bool
    max_slack_m: float
    iterations: int
    path_s: np.ndarray  # (T-1,) arc length of the reference point of x_1..x_{T-1} [m]
    ref: np.ndarray  # (T, 3) delta_p, delta_phi, delta_v of x_0..x_{T-1} as the OCP saw them


@dataclass
class MPCDecision:
    chosen: int  # index of the followed candidate
    costs: np.ndarray  # (K,) optimal cost per candidate (inf where the solve failed)
    u0: np.ndarray  # (2,) control to apply
    results: list[MPCResult] = field(default_factory=list)


class _Solve(NamedTuple):
    """One Ipopt solve of a candidate from one initial guess."""

    z: np.ndarray  # the decision vector
    stats: dict[str, Any]  # Ipopt's statistics
    success: bool
    tracking: float  # the OCP's tracking cost
    penalty: float  # the slack penalty on slacks >= 0
    max_slack: float  # [m]


class _CandidateProblem:
    """The NLP of one candidate path (built once)."""

    def __init__(
        self,
        arrays: PathArrays,
        k: int,
        n_slots: int,
        vehicle: VehicleParams,
        weights: CostWeights,
        cons: ConstraintSettings,
        road: RoadBounds,
        st: MPCSettings,
    ) -> None:
        T, M, dt = st.horizon, n_slots, st.dt
        self.T, self.M = T, M
        n = int(arrays.n_points.max())  # padded points continue the last segment straight
        s_grid = np.asarray(arrays.s[k, :n], dtype=float)
        self.s_max = float(s_grid[-1])
        kind = st.path_interpolation
        f_x = ca.interpolant(f"px{k}", kind, [s_grid], np.asarray(arrays.xy[k, :n, 0], float))
        f_y = ca.interpolant(f"py{k}", kind, [s_grid], np.asarray(arrays.xy[k, :n, 1], float))
        f_h = ca.interpolant(f"ph{k}", kind, [s_grid], np.asarray(arrays.heading[k, :n], float))
        f_v = ca.interpolant(f"pv{k}", "linear", [s_grid], np.asarray(arrays.speed[k, :n], float))
        self._interp = (f_x, f_y, f_h, f_v)
        self.path_xy = np.asarray(arrays.xy[k, :n], float)
        self.path_h = np.asarray(arrays.heading[k, :n], float)
        self.path_v = np.asarray(arrays.speed[k, :n], float)
        self.s_grid = s_grid

        X = ca.SX.sym("X", 6, T)  # x_1..x_T
        U = ca.SX.sym("U", 2, T)  # u_0..u_{T-1}
        S = ca.SX.sym("S", max(T - 1, 0))  # path arc length of x_1..x_{T-1}
        SV = ca.SX.sym("SV", M, T)  # vehicle slack per (slot, step)
        SR = ca.SX.sym("SR", T)  # road slack per step
        x0 = ca.SX.sym("x0", 6)
        ref0 = ca.SX.sym("ref0", 3)  # delta_p, delta_phi, delta_v of x_0
        phi_off = ca.SX.sym("phi_off")
        OC = ca.SX.sym("OC", 4 * M, T)  # others' circles: per slot (front x, front y, rear x, rear y)
        RF = ca.SX.sym("RF", 4, T)  # road flags: (entry front, entry rear, exit front, exit rear)
        w = weights

        g, lbg, ubg = [], [], []
        J = (
            w.w_p * ref0[0] ** 2
            + w.w_phi * ref0[1] ** 2
            + w.w_v * ref0[2] ** 2
            + w.w_vlat * x0[3] ** 2
            + w.w_omega * x0[5] ** 2
            + w.w_alat * (x0[2] * x0[5]) ** 2
        )
        prev = x0
        for i in range(T):
            nxt = ego_step_terms(
                prev[0], prev[1], prev[2], prev[3], prev[4], prev[5], U[0, i], U[1, i], vehicle, dt, ca.cos, ca.sin
            )
            g.append(X[:, i] - ca.vertcat(*nxt))
            lbg += [0.0] * 6
            ubg += [0.0] * 6
            J += w.w_delta * U[0, i] ** 2 + w.w_a * U[1, i] ** 2
            prev = X[:, i]
        # path errors and stage costs of x_1..x_{T-1}
        for i in range(T - 1):
            xi, si = X[:, i], S[i]
            rx, ry, h, vr = f_x(si), f_y(si), f_h(si), f_v(si)
            ch, sh = ca.cos(h), ca.sin(h)
            ex, ey = xi[0] - rx, xi[1] - ry
            g.append(ch * ex + sh * ey)  # foot of the perpendicular
            lbg.append(0.0)
            ubg.append(0.0)
            dp = -sh * ex + ch * ey
            dphi = xi[4] - phi_off - h
            dv = xi[2] - vr
            J += (
                w.w_p * dp**2
                + w.w_v * dv**2
                + w.w_vlat * xi[3] ** 2
                + w.w_phi * dphi**2
                + w.w_omega * xi[5] ** 2
                + w.w_alat * (xi[2] * xi[5]) ** 2
            )
        # constraints on x_1..x_T
        off, D, mg = cons.circle_offset_m, cons.veh_safe_distance_m, cons.road_margin_m
        arms = road.arms()
        for i in range(T):
            xi = X[:, i]
            c, s_ = ca.cos(xi[4]), ca.sin(xi[4])
            ego_c = ((xi[0] + off * c, xi[1] + off * s_), (xi[0] - off * c, xi[1] - off * s_))
            for j in range(M):
                for b in range(2):
                    ox, oy = OC[4 * j + 2 * b, i], OC[4 * j + 2 * b + 1, i]
                    for a in range(2):
                        d2 = (ego_c[a][0] - ox) ** 2 + (ego_c[a][1] - oy) ** 2
                        g.append(ca.sqrt(d2 + cons.eps) + SV[j, i])
                        lbg.append(D)
                        ubg.append(ca.inf)
            if st.road_constraints:
                for arm, (d, _, (low, high), sign) in enumerate(arms):
                    for a in range(2):
                        lat = sign * (-ego_c[a][0] * d[1] + ego_c[a][1] * d[0])
                        flag = RF[2 * arm + a, i]
                        g.append(flag * (low + mg - lat) - SR[i])
                        g.append(flag * (lat - (high - mg)) - SR[i])
                        lbg += [-ca.inf, -ca.inf]
                        ubg += [0.0, 0.0]
        J_track = J
        J = J + st.slack_weight * (ca.sum1(ca.vec(SV)) + ca.sumsqr(SV) + ca.sum1(SR) + ca.sumsqr(SR))

        self.nx, self.nu, self.ns, self.nsv, self.nsr = 6 * T, 2 * T, S.numel(), M * T, T
        z = ca.vertcat(ca.vec(X), ca.vec(U), S, ca.vec(SV), SR)
        p = ca.vertcat(x0, ref0, phi_off, ca.vec(OC), ca.vec(RF))
        self.np_ = p.numel()
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        opts: dict[str, bool | int | float | str] = {
            "ipopt.max_iter": st.max_iter,
            "ipopt.tol": st.tolerance,
            "ipopt.constr_viol_tol": st.constr_viol_tol,
            "ipopt.print_level": st.print_level,
            "ipopt.acceptable_tol": st.acceptable_tol,
            "ipopt.acceptable_iter": st.acceptable_iter,
            "print_time": False,
            "ipopt.sb": "yes",
        }
        self.solver = ca.nlpsol(f"mpc{k}", "ipopt", {"x": z, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self.f_track = ca.Function(f"jt{k}", [z, p], [J_track])
        # variable bounds that do not change
        lbx = np.full(z.numel(), -np.inf)
        ubx = np.full(z.numel(), np.inf)
        xs = lbx[: self.nx].reshape(T, 6)  # views: column-major vec(X) = step-major rows
        if st.min_speed_mps is not None:
            xs[:, 2] = st.min_speed_mps
        u_lo = lbx[self.nx : self.nx + self.nu].reshape(T, 2)
        u_hi = ubx[self.nx : self.nx + self.nu].reshape(T, 2)
        u_lo[:] = (-vehicle.delta_max, vehicle.a_min)
        u_hi[:] = (vehicle.delta_max, vehicle.a_max)
        o = self.nx + self.nu + self.ns
        lbx[o:] = 0.0
        if not st.soft_constraints:
            ubx[o:] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self.prev_z: np.ndarray | None = None

    def split(self, z: np.ndarray):
        T, M = self.T, self.M
        o = 0
        X = z[o : o + self.nx].reshape(T, 6)
        o += self.nx
        U = z[o : o + self.nu].reshape(T, 2)
        o += self.nu
        S = z[o : o + self.ns]
        o += self.ns
        SV = z[o : o + self.nsv].reshape(T, M)
        o += self.nsv
        SR = z[o : o + self.nsr]
        return X, U, S, SV, SR

    def join(self, X, U, S, SV, SR) -> np.ndarray:
        return np.concatenate([np.ravel(X), np.ravel(U), np.ravel(S), np.ravel(SV), np.ravel(SR)])

    def path_at(self, s: np.ndarray):
        s = np.clip(s, self.s_grid[0], self.s_grid[-1])
        return (
            np.interp(s, self.s_grid, self.path_xy[:, 0]),
            np.interp(s, self.s_grid, self.path_xy[:, 1]),
            np.interp(s, self.s_grid, self.path_h),
        )


class MPCController:
    """OCP (eq. 1) per candidate path, solved with Ipopt; follows the cheapest candidate (eq. 2)."""

    def __init__(
        self,
        ctx: TaskContext,
        paths: Sequence[Path] | PathArrays,
        weights: CostWeights = CostWeights(),
        constraints: ConstraintSettings = ConstraintSettings(),
        settings: MPCSettings = MPCSettings(),
    ) -> None:
        self.ctx = ctx
        self.arrays = paths if isinstance(paths, PathArrays) else stack_paths(list(paths))
        self.weights = weights
        self.constraints = constraints
        self.settings = settings
        self.vehicle = ctx.vehicle
        self.road = RoadBounds.for_task(ctx.scenario, ctx.task)
        n_slots = ctx.layout.n_slots
        self.problems = [
            _CandidateProblem(self.arrays, k, n_slots, self.vehicle, weights, constraints, self.road, settings)
            for k in range(self.arrays.xy.shape[0])
        ]

    @property
    def n_candidates(self) -> int:
        return len(self.problems)

    def reset(self) -> None:
        """Forget the warm starts."""
        for pb in self.problems:
            pb.prev_z = None

    # ------------------------------------------------------------------ helpers

    def predict_others(self, sit: Situation) -> np.ndarray:
        """Slots rolled with F_pred: (T+1, M, 4), index 0 = now."""
        return predict_horizon(
            np.asarray(sit.others, float),
            np.asarray(sit.curvature, float),
            self.ctx.scenario,
            self.settings.horizon,
            self.settings.dt,
        )

    def _road_flags(self, X: np.ndarray) -> np.ndarray:
        """(4, T) 0/1: (entry front, entry rear, exit front, exit rear) circle of x_1..x_T on that arm."""
        c = circles(X[:, :2], X[:, 4], self.constraints.circle_offset_m)  # (T, 2, 2)
        rb = self.road
        rows = []
        for d, stop in ((rb.entry_dir, rb.entry_stop), (rb.exit_dir, rb.exit_stop)):
            along = c[..., 0] * d[0] + c[..., 1] * d[1]  # (T, 2)
            rows += [along[:, 0] > stop, along[:, 1] > stop]
        return np.asarray(rows, float)

    def _cold_guess(self, pb: _CandidateProblem, x0: np.ndarray, s0: float, dphi0: float):
        """States on the path at the current speed, zero controls, zero slacks."""
        T, dt = self.settings.horizon, self.settings.dt
        v = max(float(x0[2]), 0.0)
        s = s0 + v * dt * np.arange(1, T + 1)
        px, py, h = pb.path_at(s)
        phi = h + (float(x0[4]) - dphi0 - pb.path_at(np.array([s0]))[2][0])  # unwrapped yaw of the ego
        X = np.zeros((T, 6))
        X[:, 0], X[:, 1], X[:, 2], X[:, 4] = px, py, v, phi
        return X, np.zeros((T, 2)), s[:-1], np.zeros((T, pb.M)), np.zeros(T)

    def _brake_guess(self, pb: _CandidateProblem, x0: np.ndarray, s0: float, dphi0: float):
        """States on the path braking at a_min from the current speed, zero steering, zero slacks."""
        T, dt = self.settings.horizon, self.settings.dt
        v = np.maximum(max(float(x0[2]), 0.0) + self.vehicle.a_min * dt * np.arange(1, T + 1), 0.0)
        s = s0 + np.cumsum(v) * dt
        px, py, h = pb.path_at(s)
        phi = h + (float(x0[4]) - dphi0 - pb.path_at(np.array([s0]))[2][0])
        X = np.zeros((T, 6))
        X[:, 0], X[:, 1], X[:, 2], X[:, 4] = px, py, v, phi
        U = np.zeros((T, 2))
        U[:, 1] = self.vehicle.a_min
        return X, U, s[:-1], np.zeros((T, pb.M)), np.zeros(T)

    def _warm_guess(self, pb: _CandidateProblem, x0: np.ndarray):
        if pb.prev_z is None:
            raise ValueError("warm start without a previous solution of this candidate")
        X, U, S, SV, SR = pb.split(pb.prev_z)
        T = self.settings.horizon
        last = ego_step(X[-1], np.zeros(2), self.vehicle, self.settings.dt)
        Xn = np.vstack([X[1:], last[None]])
        Un = np.vstack([U[1:], np.zeros((1, 2))])
        if T > 1:
            ds = (S[-1] - S[-2]) if len(S) > 1 else 0.0
            Sn = np.concatenate([S[1:], [S[-1] + ds]]) if len(S) else S
        else:
            Sn = S
        return Xn, Un, Sn, np.vstack([SV[1:], SV[-1:]]), np.concatenate([SR[1:], SR[-1:]])

    # ------------------------------------------------------------------ API

    def solve(self, sit: Situation) -> MPCResult:
        """Solve the OCP of candidate ``sit.path_index`` from ``sit`` (one, unbatched situation)."""
        st, T = self.settings, self.settings.horizon
        k = int(sit.path_index)
        pb = self.problems[k]
        x0 = np.asarray(sit.ego, float).copy()
        dp0, dphi0, dv0, q = ref_errors(x0, self.arrays, np.asarray(k), np.asarray(sit.segment))
        dp0, dphi0, dv0, s0 = float(dp0), float(dphi0), float(dv0), float(q.s)
        h0 = float(pb.path_at(np.array([s0]))[2][0])
        phi_off = float(x0[4]) - h0 - dphi0  # multiple of 2 pi
        others = self.predict_others(sit)[1:]  # (T, M, 4)
        oc = circles(others[..., :2], others[..., 3], self.constraints.circle_offset_m)  # (T, M, 2, 2)
        oc = oc.reshape(T, -1).T  # (4M, T)
        # arc-length window: what the ego can reach within the horizon, plus a margin
        v_hi = max(float(x0[2]), 0.0) + self.vehicle.a_max * T * st.dt
        s_lo = max(s0 - st.window_margin_m, float(pb.s_grid[0]))
        s_hi = min(s0 + v_hi * T * st.dt + st.window_margin_m, pb.s_max)
        lbx, ubx = pb.lbx.copy(), pb.ubx.copy()
        o = pb.nx + pb.nu
        lbx[o : o + pb.ns], ubx[o : o + pb.ns] = s_lo, s_hi

        starts = ["cold"]
        if st.warm_start and pb.prev_z is not None:
            starts = ["warm", "cold"] if st.cold_retry else ["warm"]
        t0 = time.perf_counter()
        iters = 0

        def run(guess):
            nonlocal iters
            z0 = pb.join(*guess)
            z0[o : o + pb.ns] = np.clip(z0[o : o + pb.ns], s_lo, s_hi)
            flags = self._road_flags(guess[0])
            for _ in range(st.road_region_updates + 1):
                p = np.concatenate([x0, [dp0, dphi0, dv0], [phi_off], oc.T.ravel(), flags.T.ravel()])
                sol = pb.solver(x0=z0, p=p, lbx=lbx, ubx=ubx, lbg=pb.lbg, ubg=pb.ubg)
                stats = pb.solver.stats()
                iters += int(stats.get("iter_count", 0))
                z = np.asarray(sol["x"]).ravel()
                new_flags = self._road_flags(pb.split(z)[0])
                if not st.road_constraints or np.array_equal(new_flags, flags):
                    break
                flags, z0 = new_flags, z
            _, _, _, SV, SR = pb.split(z)
            # Ipopt relaxes the slacks' bounds by ~1e-8 (bound_relax_factor): evaluate the penalty on slacks >= 0
            sl = np.clip(np.concatenate([SV.ravel(), SR]), 0.0, None)
            tracking = float(pb.f_track(z, p))
            penalty = float(st.slack_weight * (sl.sum() + (sl**2).sum()))
            return _Solve(z, stats, bool(stats.get("success", False)), tracking, penalty, float(sl.max(initial=0.0)))

        for start in starts:
            sv = run(self._warm_guess(pb, x0) if start == "warm" else self._cold_guess(pb, x0, s0, dphi0))
            if sv.success:
                break
        if st.brake_retry and sv.success and sv.max_slack > st.slack_tolerance_m:
            alt = run(self._brake_guess(pb, x0, s0, dphi0))
            if alt.success and alt.tracking + alt.penalty < sv.tracking + sv.penalty:
                sv = alt
        z, stats, success, tracking, penalty, max_slack = sv
        solve_time = time.perf_counter() - t0
        X, U, S, SV, SR = pb.split(z)
        pb.prev_z = z if success else None
        rx, ry, h = pb.path_at(S)
        vr = np.interp(np.clip(S, pb.s_grid[0], pb.s_grid[-1]), pb.s_grid, pb.path_v)
        Xc = X[: T - 1]
        ref = np.vstack(
            [
                [dp0, dphi0, dv0],
                np.stack(
                    [
                        -np.sin(h) * (Xc[:, 0] - rx) + np.cos(h) * (Xc[:, 1] - ry),
                        wrap_angle(Xc[:, 4] - h),
                        Xc[:, 2] - vr,
                    ],
                    -1,
                ),
            ]
        )
        return MPCResult(
            u0=U[0].copy(),
            u_seq=U.copy(),
            x_seq=np.vstack([x0[None], X]),
            cost=tracking + penalty,
            tracking_cost=tracking,
            success=success,
            status=str(stats.get("return_status", "")),
            solve_time_s=solve_time,
            slack_used=max_slack > st.slack_tolerance_m,
            max_slack_m=max_slack,
            iterations=iters,
            path_s=S.copy(),
            ref=ref,
        )

    def decide(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> MPCDecision:
        """Solve every candidate's OCP and follow the cheapest (failed solves rank last)."""
        results = []
        for k in range(self.n_candidates):
            sit = build_situation(self.ctx, ego, vehicles, lights, self.arrays, path_index=k)
            results.append(self.solve(sit))
        costs = np.array([r.cost if r.success else math.inf for r in results])
        if np.isfinite(costs).any():
            chosen = int(np.argmin(costs))
        else:
            chosen = int(np.argmin([r.cost for r in results]))
        return MPCDecision(chosen, costs, results[chosen].u0.copy(), results)


def trajectory_ref_errors(x_seq: np.ndarray, arrays: PathArrays, path_index: int):
    """:func:`ref_errors` of each state of a trajectory (N, 6), nearest segment searched on the whole path."""
    n = x_seq.shape[0]
    pi = np.full(n, path_index)
    seg = nearest_in_window(
        x_seq[:, :2], np.zeros(n, dtype=int), arrays, window=int(arrays.seg_len.shape[-1]), path_index=pi
    )
    dp, dphi, dv, q = ref_errors(x_seq, arrays, pi, seg)
    return dp, wrap_angle(dphi), dv, q
