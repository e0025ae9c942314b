"""Multi-step safety shield (seed paper eq. 13-14) as a QP solved with OSQP.

Given the policy's action ``u*``, find the control sequence ``U = [u_0 .. u_{n-1}]`` nearest to ``u*``
held over the horizon, such that the next ``n = steps`` predicted ego states (F_ego) keep the vehicle
and road constraints against the others' predicted states (F_pred); the red light acts through the
virtual vehicles in the slots. ``u_0`` is applied.

* If holding ``u*`` is already safe (checked on the nonlinear model), ``u*`` is returned untouched.
* Otherwise the constraints are linearized about the predicted trajectory (sensitivities by finite
  differences of the batched model), the QP is solved (warm-started, fixed sparsity, only the most
  critical vehicle pairs as rows), the result is checked on the nonlinear model, and the linearization is
  repeated about the new trajectory up to ``max_iterations`` times.
* If that fails, or the QP is infeasible: a controlled stop (strongest braking, steering held), flagged.

Actuator bounds hold in every case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import osqp
import scipy.sparse as sp

from idc_planning.settings import setting

from .constraints import ConstraintSettings, RoadBounds
from .prediction import predict_horizon
from .vehicle import VehicleParams, ego_step, ego_step_terms

Status = Literal["pass", "corrected", "fallback"]
RHO0 = 0.1  # OSQP's default initial step size


@dataclass(frozen=True)
class ShieldSettings:
    steps: int = setting(5, ge=1, le=30, doc="n_ss: predicted steps that must be safe")
    distance_m: float = setting(3.0, gt=0.0, doc="circle centre distance the shield enforces [m]")
    road_margin_m: float = setting(
        1.0, ge=0.0, doc="circle centres kept this far inside road edges [m]: 1.0 as in training keeps a car "
                         "that drifts in its lane 2.9 m (circle centres) from one at the next lane's centre")
    max_iterations: int = setting(3, ge=1, le=10, doc="re-linearizations before falling back")
    pair_radius_m: float = setting(12.0, gt=0.0, doc="vehicle circle pairs closer than this become QP rows [m]")
    max_vehicle_rows: int = setting(48, ge=4, doc="most critical vehicle rows kept in the QP")
    fd_step: float = setting(1e-4, gt=0.0, doc="finite-difference step on the controls")
    all_vehicles: bool = setting(
        True, doc="check every real vehicle within observe_radius_m (not only the task's interested slots): "
                  "the networks see a fixed selection, the safety layer must not")
    observe_radius_m: float = setting(30.0, gt=0.0, doc="vehicles within this distance are checked [m]")


@dataclass
class ShieldResult:
    u: np.ndarray  # (2,) command [rad, m/s^2]
    status: Status
    iterations: int
    u_seq: np.ndarray  # (n, 2) the shield's control sequence
    horizon: np.ndarray  # (n+1, 6) predicted ego states under u_seq
    min_distance_m: float  # smallest predicted circle distance under u_seq


class SafetyShield:
    def __init__(self, vehicle: VehicleParams, road: RoadBounds, constraints: ConstraintSettings = ConstraintSettings(),
                 settings: ShieldSettings = ShieldSettings(), dt: float = 0.1) -> None:
        self.p, self.road, self.c, self.s, self.dt = vehicle, road, constraints, settings, dt
        n = settings.steps
        self.n_u = 2 * n
        self.lo = np.tile([-vehicle.delta_max, vehicle.a_min], n)
        self.hi = np.tile([vehicle.delta_max, vehicle.a_max], n)
        # Steering and acceleration compared in units of their ranges.
        w = np.tile([1.0 / vehicle.delta_max**2, 4.0 / (vehicle.a_max - vehicle.a_min) ** 2], n)
        self._w = w
        self.n_road = 2 * 2 * n  # per step: 2 circles x (entry-or-exit lateral row, spare)
        self.n_rows = self.n_u + settings.max_vehicle_rows + self.n_road
        a = np.zeros((self.n_rows, self.n_u))
        a[: self.n_u] = np.eye(self.n_u)
        a[self.n_u:] = 1.0  # dense pattern, values replaced every solve
        self._pattern = sp.csc_matrix(a)
        self._P = sp.csc_matrix(np.diag(2.0 * w))
        # One OSQP problem with a fixed sparsity pattern, set up once; every cycle updates its data.
        self._qp = osqp.OSQP()
        self._qp.setup(self._P, np.zeros(self.n_u), self._pattern, np.full(self.n_rows, -np.inf),
                       np.full(self.n_rows, np.inf), verbose=False, warm_starting=True, polishing=False,
                       eps_abs=1e-5, eps_rel=1e-5, max_iter=4000, rho=RHO0)

    def _reset_qp(self, x0: np.ndarray) -> None:
        """Start a cycle's QPs afresh: OSQP's step size adapted to, and duals of, another cycle's constraint
        set can cost it thousands of iterations (seen), so rho and the duals are reset, the primal is warm."""
        self._qp.update_settings(rho=RHO0)
        self._qp.warm_start(x=x0, y=np.zeros(self.n_rows))

    # ------------------------------------------------------------------ model pieces

    def rollout(self, x0: np.ndarray, u_seq: np.ndarray) -> np.ndarray:
        """Predicted ego states (n+1, 6) for controls (n, 2), scalar math (fast for one state)."""
        out = np.empty((len(u_seq) + 1, 6))
        out[0] = x0
        x = tuple(float(v) for v in x0)
        for k, (d, a) in enumerate(u_seq):
            x = ego_step_terms(*x, float(d), float(a), self.p, self.dt, math.cos, math.sin)
            x = (x[0], x[1], max(x[2], 0.0), x[3], x[4], x[5])  # brakes stop the car, as in ego_step
            out[k + 1] = x
        return out

    def predict_others(self, others: np.ndarray, curvature: np.ndarray, scenario) -> np.ndarray:
        """Others' slots (n+1, M, 4) over the horizon (F_pred)."""
        return predict_horizon(np.asarray(others, float), curvature, scenario, self.s.steps, self.dt)

    def predict_others_fast(self, others: np.ndarray, curvature: np.ndarray, scenario) -> np.ndarray:
        """:meth:`predict_others` for the 10 Hz loop: the same F_pred, written out on columns."""
        n, dt = self.s.steps, self.dt
        jx, jy = scenario.spec.junction.x_range_m, scenario.spec.junction.y_range_m
        out = np.empty((n + 1,) + others.shape)
        out[0] = others
        x, y, v, phi = (others[:, i].copy() for i in range(4))
        turn = v * curvature * dt
        for k in range(1, n + 1):
            inside = (x >= jx[0]) & (x <= jx[1]) & (y >= jy[0]) & (y <= jy[1])
            x += dt * v * np.cos(phi)
            y += dt * v * np.sin(phi)
            phi = phi + np.where(inside, turn, 0.0)
            out[k, :, 0], out[k, :, 1], out[k, :, 2], out[k, :, 3] = x, y, v, phi
        return out

    def _circle_geometry(self, states: np.ndarray):
        """Ego circle centres (..., 2, 2), their sign (2,) and the heading derivative (..., 2, 2)."""
        o = self.c.circle_offset_m
        sgn = np.array([1.0, -1.0])
        cph, sph = np.cos(states[..., 4]), np.sin(states[..., 4])
        head = np.stack([cph, sph], -1)[..., None, :]
        dhead = np.stack([-sph, cph], -1)[..., None, :]
        centre = states[..., None, :2] + sgn[:, None] * o * head
        return centre, sgn[:, None] * o * dhead

    def _vehicle_terms(self, states: np.ndarray, others_pred: np.ndarray):
        """Distances (n, M, 2, 2) of ego circles (steps 1..n) to other circles and their (px, py, phi) gradient."""
        ce, dce = self._circle_geometry(states[1:])  # (n, 2, 2)
        oc = np.stack([np.cos(others_pred[1:, :, 3]), np.sin(others_pred[1:, :, 3])], -1)
        co = others_pred[1:, :, None, :2] + np.array([1.0, -1.0])[:, None] * self.c.circle_offset_m * oc[:, :, None, :]
        diff = ce[:, None, :, None, :] - co[:, :, None, :, :]  # (n, M, 2e, 2o, 2)
        dist = np.sqrt((diff**2).sum(-1) + 1e-12)
        unit = diff / dist[..., None]
        g_phi = (unit * dce[:, None, :, None, :]).sum(-1)
        return dist, unit, g_phi

    def _road_terms(self, states: np.ndarray):
        """Lateral coordinate (n, 2 circles), its gradient, and the bounds, per step on entry or exit arm."""
        ce, dce = self._circle_geometry(states[1:])
        r, m = self.road, self.s.road_margin_m
        lat = np.zeros(ce.shape[:2])
        grad_p = np.zeros(ce.shape)
        grad_phi = np.zeros(ce.shape[:2])
        lo = np.full(ce.shape[:2], -np.inf)
        hi = np.full(ce.shape[:2], np.inf)
        for d, stop, (low, high), sign in r.arms():
            normal = sign * np.array([-d[1], d[0]])
            on = ce[..., 0] * d[0] + ce[..., 1] * d[1] > stop
            lat = np.where(on, ce @ normal, lat)
            grad_p = np.where(on[..., None], normal, grad_p)
            grad_phi = np.where(on, dce @ normal, grad_phi)
            lo = np.where(on, low + m, lo)
            hi = np.where(on, high - m, hi)
        return lat, grad_p, grad_phi, lo, hi

    def _distances(self, states: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Circle centre distances (n, M, 2 ego, 2 other) between ``states`` (n, 6) and slots (n, M, 4)."""
        o = self.c.circle_offset_m
        sgn = np.array([1.0, -1.0])[:, None]
        eh = np.stack([np.cos(states[:, 4]), np.sin(states[:, 4])], -1) * o
        ce = states[:, None, :2] + sgn * eh[:, None, :]  # (n, 2, 2)
        oh = np.stack([np.cos(others[..., 3]), np.sin(others[..., 3])], -1) * o
        co = others[:, :, None, :2] + sgn * oh[:, :, None, :]  # (n, M, 2, 2)
        diff = ce[:, None, :, None, :] - co[:, :, None, :, :]
        return np.sqrt((diff * diff).sum(-1))

    def _set_limits(self, x0: np.ndarray, others_now: np.ndarray) -> None:
        """Required distance per circle pair: ``distance_m``, or the current distance if closer already.

        A stopped ego cannot back away from a car that stopped close to it; demanding the full distance
        would make every cycle infeasible. The shield demands "no closer than now" for such pairs instead.
        """
        if not others_now.shape[0]:
            self._limit = np.zeros((0, 2, 2))
            return
        d_now = self._distances(np.asarray(x0, float)[None], others_now[None])[0]
        self._limit = np.minimum(self.s.distance_m, d_now - 1e-3)

    def is_safe(self, states: np.ndarray, others_pred: np.ndarray) -> tuple[bool, float]:
        """Whether ``states`` (n+1, 6) keep every constraint at steps 1..n; and the smallest circle distance."""
        dmin = math.inf
        if others_pred.shape[1]:
            dist = self._distances(states[1:], others_pred[1:])
            dmin = float(dist.min())
            limit = getattr(self, "_limit", None)
            if limit is None or limit.shape != dist.shape[1:]:
                limit = np.full(dist.shape[1:], self.s.distance_m)
            if np.any(dist < limit - 1e-9):
                return False, dmin
        o = self.c.circle_offset_m
        head = np.stack([np.cos(states[1:, 4]), np.sin(states[1:, 4])], -1) * o
        ce = states[1:, None, :2] + np.array([1.0, -1.0])[:, None] * head[:, None, :]
        m = self.s.road_margin_m
        for d, stop, (low, high), sign in self.road.arms():
            along = ce[..., 0] * d[0] + ce[..., 1] * d[1]
            lat = sign * (ce[..., 1] * d[0] - ce[..., 0] * d[1])
            if np.any((along > stop) & ((lat < low + m - 1e-9) | (lat > high - m + 1e-9))):
                return False, dmin
        return True, dmin

    def _sensitivities(self, x0: np.ndarray, u_seq: np.ndarray) -> np.ndarray:
        """d state_k / d U (n, 6, 2n) by forward differences of one batched rollout."""
        n, h = self.s.steps, self.s.fd_step
        U = np.tile(u_seq.reshape(1, -1), (self.n_u + 1, 1))
        U[1:] += h * np.eye(self.n_u)
        x = np.tile(x0, (self.n_u + 1, 1))
        states = []
        for k in range(n):
            x = ego_step(x, U[:, 2 * k: 2 * k + 2], self.p, self.dt)
            states.append(x)
        X = np.stack(states)  # (n, 2n+1, 6)
        return np.transpose((X[:, 1:] - X[:, :1]) / h, (0, 2, 1))

    # ------------------------------------------------------------------ the shield

    def solve(self, x0: np.ndarray, u_policy: np.ndarray, others_pred: np.ndarray,
              delta_hold: float | None = None, delta_rate: float | None = None) -> ShieldResult:
        """The safe command for ego state ``x0`` given the policy's ``u_policy`` and the others' prediction.

        ``delta_rate`` [rad per step], with ``delta_hold`` the present front-wheel angle, bounds how far the
        steering of every step of the sequence may move from the previous one (a steering actuator's rate).
        """
        n = self.s.steps
        self._bounds(delta_hold, delta_rate)
        u_ref = np.clip(np.asarray(u_policy, dtype=float), self._lo[:2], self._hi[:2])
        self._set_limits(x0, others_pred[0])
        U = np.tile(u_ref, (n, 1))
        X = self.rollout(x0, U)
        safe, dmin = self.is_safe(X, others_pred)
        if safe:
            return ShieldResult(u_ref, "pass", 0, U, X, dmin)
        q = -2.0 * self._w * U.reshape(-1)
        # Warm start from the policy's sequence; re-linearizations within this cycle then start from the
        # previous QP's solution.
        self._reset_qp(U.reshape(-1))
        for it in range(1, self.s.max_iterations + 1):
            ok, U_new = self._qp_step(x0, U, X, others_pred, q)
            if not ok:
                break
            U = U_new
            X = self.rollout(x0, U)
            safe, dmin = self.is_safe(X, others_pred)
            if safe:
                return ShieldResult(U[0].copy(), "corrected", it, U, X, dmin)
        return self._fallback(x0, others_pred, delta_hold if delta_hold is not None else u_ref[0], it)

    def _bounds(self, delta_hold: float | None, delta_rate: float | None) -> None:
        """Per-cycle control bounds: the actuator limits, narrowed by the steering rate around ``delta_hold``
        (step k may reach ``delta_hold +- (k + 1) * delta_rate``)."""
        if delta_rate is None or delta_hold is None or not math.isfinite(delta_hold):
            self._lo, self._hi = self.lo, self.hi  # read only
            return
        self._lo, self._hi = self.lo.copy(), self.hi.copy()
        reach = delta_rate * np.arange(1, self.s.steps + 1)
        self._lo[0::2] = np.clip(delta_hold - reach, self.lo[0::2], self.hi[0::2])
        self._hi[0::2] = np.clip(delta_hold + reach, self.lo[0::2], self.hi[0::2])

    def _qp_step(self, x0, U, X, others_pred, q) -> tuple[bool, np.ndarray]:
        n = self.s.steps
        S = self._sensitivities(x0, U)  # (n, 6, 2n)
        u_bar = U.reshape(-1)
        A = np.zeros((self.n_rows, self.n_u))
        lo = np.full(self.n_rows, -np.inf)
        hi = np.full(self.n_rows, np.inf)
        A[: self.n_u] = np.eye(self.n_u)
        lo[: self.n_u], hi[: self.n_u] = self._lo, self._hi
        row = self.n_u
        if others_pred.shape[1]:
            dist, unit, g_phi = self._vehicle_terms(X, others_pred)
            flat = dist.reshape(n, -1)
            order = np.argsort(dist.reshape(-1))
            order = order[dist.reshape(-1)[order] < self.s.pair_radius_m][: self.s.max_vehicle_rows]
            k_idx = order // flat.shape[1]
            rest = np.unravel_index(order % flat.shape[1], dist.shape[1:])
            g = np.zeros((len(order), 6))
            g[:, 0:2] = unit[(k_idx,) + rest]
            g[:, 4] = g_phi[(k_idx,) + rest]
            G = np.einsum("rs,rsu->ru", g, S[k_idx])
            r = len(order)
            A[row:row + r] = G
            lo[row:row + r] = self._limit[rest] - dist[(k_idx,) + rest] + G @ u_bar
        row = self.n_u + self.s.max_vehicle_rows
        lat, grad_p, grad_phi, rlo, rhi = self._road_terms(X)
        g = np.zeros((n, 2, 6))
        g[..., 0:2] = grad_p
        g[..., 4] = grad_phi
        G = np.einsum("kcs,ksu->kcu", g, S).reshape(-1, self.n_u)
        base = (lat.reshape(-1) - G @ u_bar)
        finite = np.isfinite(rlo.reshape(-1))
        A[row:row + 2 * n] = np.where(finite[:, None], G, 0.0)
        lo[row:row + 2 * n] = np.where(finite, rlo.reshape(-1) - base, -np.inf)
        hi[row:row + 2 * n] = np.where(finite, rhi.reshape(-1) - base, np.inf)
        self._qp.update(q=q, l=lo, u=hi, Ax=_csc_values(A, self._pattern))
        res = self._qp.solve(raise_error=False)  # a failed solve is a fallback, not an exception
        if res.info.status_val not in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            return False, U
        x = np.clip(res.x, self._lo, self._hi)
        self.last_qp = (A, lo, hi, x)
        return True, x.reshape(n, 2)

    def _fallback(self, x0, others_pred, delta_hold: float, iterations: int) -> ShieldResult:
        u = np.array([float(np.clip(delta_hold, -self.p.delta_max, self.p.delta_max)), self.p.a_min])
        U = np.tile(u, (self.s.steps, 1))
        X = self.rollout(x0, U)
        return ShieldResult(u, "fallback", iterations, U, X, self.is_safe(X, others_pred)[1])


def _csc_values(a: np.ndarray, pattern: sp.csc_matrix) -> np.ndarray:
    """Entries of dense ``a`` in the CSC data order of ``pattern`` (OSQP's ``Ax`` update)."""
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
    return a[pattern.indices, cols]
