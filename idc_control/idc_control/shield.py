"""Multi-step safety shield (seed paper eq. 13-14) as a QP solved with DAQP or OSQP.

Given the policy's action ``u*``, find the control sequence ``U = [u_0 .. u_{n-1}]`` nearest to ``u*``
held over the horizon, such that the next ``n = steps`` predicted ego states (F_ego) keep the vehicle
and road constraints against the others' predicted states (F_pred); the red light acts through the
virtual vehicles in the slots. ``u_0`` is applied.

* If holding ``u*`` is already safe (checked on the nonlinear model), ``u*`` is returned untouched.
* Otherwise the constraints are linearized about the predicted trajectory (sensitivities by finite
  differences of the compiled model, :mod:`idc_control.shield_kernels`), the QP is solved (only the most
  critical vehicle pairs as rows), the result is checked on the nonlinear model, and the linearization is
  repeated about the new trajectory up to ``max_iterations`` times.
* The QP (``solver``) is small and dense (2 n controls, at most ``max_vehicle_rows`` + 4 n rows): DAQP's dual
  active set solves it exactly in about 25 us; OSQP (ADMM, warm-started, one fixed sparsity pattern) takes
  about 0.6 ms with its update, and its inexact solutions fail the nonlinear check more often.
* Terminal stopping condition (on by default, ``stopping_tail_s``): from the horizon's last state the ego must
  still be able to brake to a standstill (after a reaction time, at the vehicle's ``a_min``) behind every
  vehicle and virtual wall ahead, the others braking at ``stopping_others_decel_mps2``: the safe longitudinal
  distance of Shalev-Shwartz, Shammah and Shashua ("On a Formal Model of Safe and Scalable Self-driving Cars",
  2017) evaluated on the ego model. A sequence that keeps the horizon but not this condition gets its
  acceleration capped (bisection) until it does. The horizon alone cannot see a standing queue that is
  more than 1 s of travel away.
* If that fails, or the QP is infeasible: a controlled stop (strongest braking; the steering held, or the angle
  the caller gives: the tracker's follows the chosen path), flagged.

Actuator bounds hold in every case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from idc_planning.settings import setting

from . import shield_kernels as kernels
from .constraints import ConstraintSettings, RoadBounds
from .vehicle import VehicleParams

Status = Literal["pass", "corrected", "fallback"]
RHO0 = 0.1  # OSQP's default initial step size
DAQP_INF = 1e30  # DAQP reads bounds at or beyond this as absent
DAQP_OPTIMAL = 1  # DAQP's exit flag of an optimal solution
TAIL_LATERAL_M = 6.0  # stopping condition: a leader is within this of the ego's axis [m] (two lanes: the
#   distance check decides; a narrow window loses the leader once the ego has turned a little)
TAIL_CONE_RAD = math.pi / 4  # ... and heads within this of the ego's heading [rad]


@dataclass(frozen=True)
class ShieldSettings:
    steps: int = setting(
        10,
        ge=1,
        le=30,
        doc="n_ss: predicted steps that must be safe (paper: 5; 10 = 1 s covers braking from "
        "4 m/s; docs/ARCHITECTURE.md)",
    )
    distance_m: float = setting(3.0, gt=0.0, doc="circle centre distance the shield enforces [m]")
    road_margin_m: float = setting(
        1.0, ge=0.0, doc="circle centres kept this far inside road edges [m] (as in training)"
    )
    max_iterations: int = setting(3, ge=1, le=10, doc="re-linearizations before falling back")
    solver: Literal["daqp", "osqp"] = setting(
        "daqp",
        doc="QP solver: daqp (dense dual active set, exact) or osqp (ADMM, slower with its matrix "
        "update); timings in docs/BENCHMARKS.md",
    )
    pair_radius_m: float = setting(12.0, gt=0.0, doc="vehicle circle pairs closer than this become QP rows [m]")
    max_vehicle_rows: int = setting(48, ge=4, doc="most critical vehicle rows kept in the QP")
    fd_step: float = setting(1e-4, gt=0.0, doc="finite-difference step on the controls")
    all_vehicles: bool = setting(
        True,
        doc="check every real vehicle within observe_radius_m (not only the task's interested slots): "
        "the networks see a fixed selection, the safety layer must not",
    )
    observe_radius_m: float = setting(30.0, gt=0.0, doc="vehicles within this distance are checked [m]")
    stopping_tail_s: float = setting(
        8.0,
        ge=0.0,
        le=15.0,
        doc="terminal stopping condition: from the horizon's last state the ego must be able to brake to a "
        "standstill (after stopping_reaction_s, at the vehicle's a_min) behind every vehicle and virtual wall "
        "ahead, within at most this long [s]; 0 = off (the paper's shield, which cannot stop a car that "
        "approaches a standing queue at speed)",
    )
    stopping_reaction_s: float = setting(
        0.2,
        ge=0.0,
        le=2.0,
        doc="reaction time of the stopping condition: the horizon's last command is kept this long before braking [s]",
    )
    stopping_others_decel_mps2: float = setting(
        6.0,
        ge=0.0,
        le=10.0,
        doc="others ahead are assumed to brake to a stop at this deceleration [m/s^2] "
        "(RSS's leader braking); 0 = they drive on at constant speed",
    )
    stopping_tail_standing_mps: float = setting(
        0.5,
        ge=0.0,
        doc="the stopping condition also covers every vehicle ahead slower than this [m/s], "
        "whatever its heading and lane (a car standing across the path, a virtual wall); "
        "0 = leaders in the ego's lane only",
    )
    stopping_merging_brake: bool = setting(
        True,
        doc="the stopping condition also assumes that a car merging into or crossing the ego's path ahead "
        "brakes at stopping_others_decel_mps2 along its predicted path (a car that turns into the "
        "ego's lane and brakes there)",
    )
    stopping_side_traffic: bool = setting(
        True,
        doc="a car that goes on against its light (inside the junction on red, or unable to stop at its "
        "line; idc_control.right_of_way.crossing_on_red) is checked coming in at any angle short of "
        "head-on (a red-light runner meets a turning ego at 110 degrees or more), and after the ego "
        "stands too; off: like every other car, within 96 degrees of the ego's heading and until the "
        "ego stands",
    )
    stopping_search_steps: int = setting(
        8,
        ge=0,
        le=20,
        doc="bisections of the acceleration cap that keeps the stopping condition before the "
        "shield falls back to full braking (0: fall back at once)",
    )


@dataclass
class ShieldResult:
    u: np.ndarray  # (2,) command [rad, m/s^2]
    status: Status
    iterations: int
    u_seq: np.ndarray  # (n, 2) the shield's control sequence
    horizon: np.ndarray  # (n+1, 6) predicted ego states under u_seq
    min_distance_m: float  # smallest predicted circle distance under u_seq
    capped: bool = False  # corrected by capping the acceleration for the stopping condition (not the QP's own)


@dataclass
class CycleProblem:
    """One control cycle's shield problem: set up once per :meth:`SafetyShield.solve` (:meth:`SafetyShield.problem`)
    and passed to every check of that cycle, so that no check reads what another cycle left behind."""

    limit: np.ndarray  # (M, 2, 2) required distance per circle pair [m] (no closer than now where closer already)
    margin: float  # road margin [m] (no further out than now where in it already)
    lo: np.ndarray  # (2n,) control bounds of the sequence [rad, m/s^2]: the actuator's, narrowed by the rate
    hi: np.ndarray
    delta_tail: float | None  # front-wheel angle of the stop the stopping condition checks [rad]; None: u_end's
    stop_path: tuple  # the path that stop steers along (SafetyShield.stop_path), or kernels.NO_STOP_PATH
    work: np.ndarray  # (M, 2, 2) scratch of the safety check
    after_stop: np.ndarray  # (M,) bool: cars a standing ego must stay clear of (stopping_tail_safe)


class SafetyShield:
    def __init__(
        self,
        vehicle: VehicleParams,
        road: RoadBounds,
        constraints: ConstraintSettings = ConstraintSettings(),
        settings: ShieldSettings = ShieldSettings(),
        dt: float = 0.1,
    ) -> None:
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
        self._A = np.zeros((self.n_rows, self.n_u))  # rows 0..n_u-1: the identity (the control bounds)
        self._lo_rows = np.empty(self.n_rows)
        self._hi_rows = np.empty(self.n_rows)
        self._tail_steps = int(round(settings.stopping_tail_s / dt))  # 0: no stopping condition
        self._reaction_steps = int(round(settings.stopping_reaction_s / dt))
        self._model = kernels.ModelParams.of(vehicle)
        kernels.warm_up()
        arms = road.arms()
        self._road = (
            np.array([a[0] for a in arms], float),
            np.array([a[1] for a in arms], float),
            np.array([a[2] for a in arms], float),
            np.array([a[3] for a in arms], float),
        )
        self.last_problem: CycleProblem | None = None  # the last solve's problem (brake() reuses it)
        self._qp = None
        if settings.solver == "daqp":  # dense Hessian; the first n_u rows of A (identity) go in as simple bounds
            self._H = 2.0 * np.diag(w)
            self._sense = np.zeros(self.n_rows, dtype=np.int32)
            self._bu, self._bl = np.empty(self.n_rows), np.empty(self.n_rows)
        else:
            # One OSQP problem with a fixed (dense) sparsity pattern, set up once; every cycle updates its data.
            pattern = np.ones((self.n_rows, self.n_u))
            pattern[: self.n_u] = np.eye(self.n_u)
            pattern = sp.csc_matrix(pattern)
            self._ax_rows = pattern.indices  # OSQP's Ax: the dense matrix's entries in CSC order
            self._ax_cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
            self._qp = osqp.OSQP()
            self._qp.setup(
                sp.csc_matrix(np.diag(2.0 * w)),
                np.zeros(self.n_u),
                pattern,
                np.full(self.n_rows, -np.inf),
                np.full(self.n_rows, np.inf),
                verbose=False,
                warm_starting=True,
                polishing=False,
                eps_abs=1e-5,
                eps_rel=1e-5,
                max_iter=4000,
                rho=RHO0,
            )

    def _reset_qp(self, x0: np.ndarray) -> None:
        """Start a cycle's QPs afresh: OSQP's step size adapted to, and duals of, another cycle's constraint
        set can cost it thousands of iterations (seen), so rho and the duals are reset, the primal is warm.
        DAQP starts every solve from an empty working set and needs nothing."""
        if self._qp is not None:
            self._qp.update_settings(rho=RHO0)
            self._qp.warm_start(x=x0, y=np.zeros(self.n_rows))

    # ------------------------------------------------------------------ model pieces

    def rollout(self, x0: np.ndarray, u_seq: np.ndarray) -> np.ndarray:
        """Predicted ego states (n+1, 6) for controls (n, 2) (F_ego, speeds kept >= 0 as in ``ego_step``)."""
        u_seq = np.ascontiguousarray(u_seq, dtype=float)
        out = np.empty((len(u_seq) + 1, 6))
        kernels.rollout(np.ascontiguousarray(x0, dtype=float), u_seq, self._model, self.dt, out)
        return out

    @property
    def prediction_steps(self) -> int:
        """Steps of F_pred :meth:`solve` uses: the horizon's, then the stopping condition's (for drivers who do not
        brake)."""
        return self.s.steps + self._tail_steps

    def predict_others(
        self, others: np.ndarray, curvature: np.ndarray, scenario, steps: int | None = None
    ) -> np.ndarray:
        """Others' slots (steps+1, M, 4): F_pred (:func:`~idc_control.prediction.predict_horizon`), compiled for
        the 10 Hz loop (tested equal), over the horizon (default) or ``steps`` (e.g. :attr:`prediction_steps`)."""
        j = scenario.spec.junction
        out = np.empty(((self.s.steps if steps is None else steps) + 1,) + np.shape(others))
        kernels.predict_others(
            np.ascontiguousarray(others, dtype=float),
            np.ascontiguousarray(curvature, dtype=float),
            float(j.x_range_m[0]),
            float(j.x_range_m[1]),
            float(j.y_range_m[0]),
            float(j.y_range_m[1]),
            self.dt,
            out,
        )
        return out

    def problem(
        self,
        x0: np.ndarray,
        others_now: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        delta_tail: float | None = None,
        stop_path: tuple | None = None,
        after_stop: np.ndarray | None = None,
    ) -> CycleProblem:
        """The cycle's :class:`CycleProblem` for ego state ``x0`` and the others now (M, 4): required distance per
        circle pair ``distance_m``, or the current distance if closer already; the road margin ``road_margin_m``,
        or less if a circle centre is in the margin already; the control ``bounds`` (lo, hi) (default: the
        actuator limits); the stop the stopping condition checks (``delta_tail``, ``stop_path``); the cars a
        standing ego must stay clear of (``after_stop`` (M,) bool, default none).

        A stopped ego cannot back away from a car that stopped close to it, nor sideways out of the margin;
        demanding the full distance would make every cycle infeasible (a controlled stop for ever). The shield
        demands "no closer than now" for such pairs and "no further out than now" at the road edge instead.
        """
        m = others_now.shape[0]
        limit = np.empty((m, 2, 2))
        x0 = np.ascontiguousarray(x0, dtype=float)
        kernels.required_distances(
            x0, np.ascontiguousarray(others_now), self.s.distance_m, self.c.circle_offset_m, limit
        )
        # likewise the road band: a car that stands with a circle centre in the margin cannot move it out
        # within a step (position does not depend on the command), so "no further out than now"
        excess = kernels.road_excess(x0, self.c.circle_offset_m, *self._road, self.s.road_margin_m)
        margin = max(self.s.road_margin_m - excess - 1e-6, 0.0) if excess > 0.0 else self.s.road_margin_m
        lo, hi = bounds if bounds is not None else (self.lo, self.hi)
        flags = np.zeros(m, dtype=np.bool_) if after_stop is None else np.ascontiguousarray(after_stop, dtype=np.bool_)
        if flags.shape != (m,):
            raise ValueError(f"after_stop: expected {m} flags (one per vehicle), got shape {flags.shape}")
        return CycleProblem(
            limit,
            margin,
            lo,
            hi,
            delta_tail,
            kernels.NO_STOP_PATH if stop_path is None else stop_path,
            np.empty((m, 2, 2)),
            flags,
        )

    def is_safe(
        self,
        states: np.ndarray,
        others_pred: np.ndarray,
        u_end: np.ndarray | None = None,
        problem: CycleProblem | None = None,
    ) -> tuple[bool, float]:
        """Whether ``states`` (n+1, 6) keep every constraint at steps 1..n and, with ``stopping_tail_s``, the
        stopping condition from the last state (the last command ``u_end`` (2,) [rad, m/s^2] kept over the
        reaction time; default: wheels straight, no acceleration); and the smallest circle distance.

        The limits, margin and checked stop are those of ``problem`` (e.g. :attr:`last_problem`); without one,
        ``distance_m`` for every pair, ``road_margin_m`` and a stop at the sequence's angle."""
        others_pred = np.ascontiguousarray(others_pred, dtype=float)
        m = others_pred.shape[1]
        if problem is None or problem.limit.shape[0] != m:
            limit = np.full((m, 2, 2), self.s.distance_m)
            problem = CycleProblem(
                limit,
                self.s.road_margin_m,
                self.lo,
                self.hi,
                None if problem is None else problem.delta_tail,
                kernels.NO_STOP_PATH if problem is None else problem.stop_path,
                np.empty((m, 2, 2)),
                np.zeros(m, dtype=np.bool_),
            )
        states = np.ascontiguousarray(states, dtype=float)
        safe, dmin = kernels.is_safe(
            states, others_pred, problem.limit, self.c.circle_offset_m, *self._road, problem.margin, problem.work
        )
        u = np.zeros(2) if u_end is None else np.ascontiguousarray(u_end, dtype=float)
        return bool(safe) and self._can_stop(states, u, others_pred, problem), float(dmin)

    def _can_stop(self, states: np.ndarray, u_end: np.ndarray, others_pred: np.ndarray, prob: CycleProblem) -> bool:
        """The terminal stopping condition (:func:`~idc_control.shield_kernels.stopping_tail_safe`) from the last
        of ``states`` with the last command ``u_end``, the wheels at the controlled stop's angle where
        :meth:`solve` was given one (``delta_stop``); True where it is off or nobody is near."""
        if self._tail_steps == 0 or not others_pred.shape[1]:
            return True
        if prob.delta_tail is not None:  # the stop the fallback would drive: its angle, the last acceleration
            u_end = np.array([prob.delta_tail, u_end[1]])
        s = self.s
        now = np.ascontiguousarray(others_pred[0])
        return bool(
            kernels.stopping_tail_safe(
                states[-1],
                u_end,
                now,
                (states.shape[0] - 1) * self.dt,
                prob.limit,
                self._model,
                self.dt,
                self.p.a_min,
                self.c.circle_offset_m,
                self._tail_steps,
                self._reaction_steps,
                TAIL_LATERAL_M,
                math.cos(TAIL_CONE_RAD),
                s.stopping_tail_standing_mps,
                s.stopping_others_decel_mps2,
                others_pred,
                states.shape[0] - 1,
                s.stopping_merging_brake,
                prob.stop_path,
                self.crossing_cosines(prob.after_stop),
                prob.after_stop,
            )
        )

    def crossing_cosines(self, on_red: np.ndarray) -> np.ndarray:
        """Per vehicle (M,): the cosine of the largest heading difference to the ego's at which the stopping
        condition still takes it for a car crossing or merging into the ego's path: ``kernels.SIDE_CROSSING_COS``
        for one flagged ``on_red`` (it goes on against its light) with ``stopping_side_traffic``, else
        ``kernels.CROSSING_COS`` (traffic with a green light keeps its give-way rules: the yield wall, and the
        oncoming turners that wait for the ego)."""
        out = np.full(len(on_red), kernels.CROSSING_COS)
        if self.s.stopping_side_traffic:
            out[on_red] = kernels.SIDE_CROSSING_COS
        return out

    def _check(
        self, x0: np.ndarray, U: np.ndarray, others_pred: np.ndarray, prob: CycleProblem
    ) -> tuple[np.ndarray, bool, bool, float]:
        """Roll-out (n+1, 6) of ``U`` (n, 2) from ``x0``, whether it keeps the horizon's constraints (limits of
        this solve), whether it also keeps the stopping condition, and the smallest circle distance [m]."""
        X = np.empty((U.shape[0] + 1, 6))
        safe, dmin = kernels.rollout_is_safe(
            x0,
            U,
            others_pred,
            prob.limit,
            self._model,
            self.dt,
            self.c.circle_offset_m,
            *self._road,
            prob.margin,
            prob.work,
            X,
        )
        can_stop = bool(safe) and self._can_stop(X, U[-1], others_pred, prob)
        return X, bool(safe), can_stop, float(dmin)

    def _first_step_safe(self, X: np.ndarray, others_pred: np.ndarray, prob: CycleProblem) -> bool:
        """Whether step 1 of the roll-out ``X`` keeps the vehicle and road constraints (limits of this solve)."""
        safe, _ = kernels.is_safe(
            X[:2], others_pred[:2], prob.limit, self.c.circle_offset_m, *self._road, prob.margin, prob.work
        )
        return bool(safe)

    def _cap_acceleration(
        self, x0: np.ndarray, U: np.ndarray, others_pred: np.ndarray, prob: CycleProblem
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The sequence nearest to ``U`` (its steering kept, its accelerations capped at one value, found by
        bisection) that keeps the horizon and the stopping condition: (U, roll-out, smallest distance), or None
        where braking at ``a_min`` throughout does not keep them either."""
        Uc = U.copy()
        a_lo, a_hi = float(prob.lo[1]), float(U[:, 1].max())
        Uc[:, 1] = a_lo
        X, _, ok, dmin = self._check(x0, Uc, others_pred, prob)
        if not ok:
            return None
        best = (Uc.copy(), X, dmin)
        for _ in range(self.s.stopping_search_steps):
            mid = 0.5 * (a_lo + a_hi)
            np.minimum(U[:, 1], mid, out=Uc[:, 1])
            X, _, ok, dmin = self._check(x0, Uc, others_pred, prob)
            if ok:
                a_lo, best = mid, (Uc.copy(), X, dmin)
            else:
                a_hi = mid
        return best

    # ------------------------------------------------------------------ the shield

    def solve(
        self,
        x0: np.ndarray,
        u_policy: np.ndarray,
        others_pred: np.ndarray,
        delta_hold: float | None = None,
        delta_rate: float | None = None,
        delta_stop: float | None = None,
        stop_path: tuple | None = None,
        after_stop: np.ndarray | None = None,
    ) -> ShieldResult:
        """The safe command for ego state ``x0`` given the policy's ``u_policy`` and the others' prediction.

        A command is safe when its sequence keeps the horizon's constraints and, from the horizon's end, the ego
        can still brake to a standstill behind everything ahead (:attr:`ShieldSettings.stopping_tail_s`). Where
        the policy's sequence (or the QP's) keeps the horizon but not the stopping condition, its acceleration is
        capped (:meth:`_cap_acceleration`). ``delta_rate`` [rad per step], with ``delta_hold`` the present
        front-wheel angle, bounds how far the steering of every step of the sequence may move from the previous
        one (a steering actuator's rate). ``delta_stop`` [rad] is the front-wheel angle of the controlled stop
        (e.g. one that follows the path, within the rate of ``delta_hold``); without it the stop holds
        ``delta_hold`` (else the policy's angle); the stopping condition is checked for that same stop (a
        sequence whose last angle would curve the checked stop around what is ahead would otherwise pass while
        the fallback brakes straight into it). ``stop_path`` (:meth:`stop_path`) is the path
        the controlled stop follows (the tracker's path-keeping stop steers back onto it every cycle): the
        stopping condition then checks the stop steered along it after the reaction time, not a constant angle
        (which, from a horizon that ends turning, would swerve the checked stop away from what it must stop for).
        ``after_stop`` (M,) flags the cars (one per vehicle of ``others_pred``) that the ego must not stand in
        the path of (cars going on against their red light: the tracker's :func:`crossing_on_red`).
        Where no sequence is found, the fallback: braking at ``a_min``.
        """
        n = self.s.steps
        x0 = np.ascontiguousarray(x0, dtype=float)
        others_pred = np.ascontiguousarray(others_pred, dtype=float)
        lo, hi = self._bounds(delta_hold, delta_rate)
        u_ref = np.clip(np.asarray(u_policy, dtype=float), lo[:2], hi[:2])
        if delta_stop is not None and math.isfinite(delta_stop):
            stop = float(np.clip(delta_stop, lo[0], hi[0]))
        else:  # the fallback holds the present angle: the condition checks that same stop, not the sequence's
            stop = delta_hold if delta_hold is not None and math.isfinite(delta_hold) else float(u_ref[0])
        prob = self.problem(x0, others_pred[0], (lo, hi), stop, stop_path, after_stop)
        self.last_problem = prob
        U = np.empty((n, 2))
        U[:] = u_ref
        X, horizon_ok, safe, dmin = self._check(x0, U, others_pred, prob)
        if safe:
            return ShieldResult(u_ref, "pass", 0, U, X, dmin)
        if horizon_ok:
            return self._capped(x0, U, others_pred, stop, 0, prob)
        if not self._first_step_safe(X, others_pred, prob):
            # the position and heading one step ahead do not depend on the command (eq. 3 moves them with the
            # present speeds): no command satisfies step 1, so no QP can be feasible
            return self._fallback(x0, others_pred, stop, 0, prob)
        q = -2.0 * self._w * U.reshape(-1)
        # Warm start from the policy's sequence; re-linearizations within this cycle then start from the
        # previous QP's solution.
        self._reset_qp(U.reshape(-1))
        it = 0
        for it in range(1, self.s.max_iterations + 1):
            ok, U_new = self._qp_step(x0, U, X, others_pred, q, prob)
            if not ok:
                break
            U = U_new
            X, horizon_ok, safe, dmin = self._check(x0, U, others_pred, prob)
            if safe:
                return ShieldResult(U[0].copy(), "corrected", it, U, X, dmin)
            if horizon_ok:
                return self._capped(x0, U, others_pred, stop, it, prob)
        # the QP found nothing (its linearization is poor where the ego stands: speeds cannot go below 0); the
        # policy's steering with its acceleration capped may still keep everything
        U[:] = u_ref
        return self._capped(x0, U, others_pred, stop, it, prob)

    def _capped(
        self, x0: np.ndarray, U: np.ndarray, others_pred: np.ndarray, stop: float, it: int, prob: CycleProblem
    ) -> ShieldResult:
        """:meth:`_cap_acceleration` of ``U`` as a corrected result, or the fallback where none exists."""
        capped = self._cap_acceleration(x0, U, others_pred, prob)
        if capped is None:
            return self._fallback(x0, others_pred, stop, it, prob)
        Uc, X, dmin = capped
        return ShieldResult(Uc[0].copy(), "corrected", it, Uc, X, dmin, capped=True)

    def _bounds(self, delta_hold: float | None, delta_rate: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Per-cycle control bounds (lo, hi) (2n,): the actuator limits, narrowed by the steering rate around
        ``delta_hold`` (step k may reach ``delta_hold +- (k + 1) * delta_rate``)."""
        if delta_rate is None or delta_hold is None or not math.isfinite(delta_hold):
            return self.lo, self.hi  # read only
        lo, hi = self.lo.copy(), self.hi.copy()
        reach = delta_rate * np.arange(1, self.s.steps + 1)
        lo[0::2] = np.clip(delta_hold - reach, self.lo[0::2], self.hi[0::2])
        hi[0::2] = np.clip(delta_hold + reach, self.lo[0::2], self.hi[0::2])
        return lo, hi

    def _qp_step(self, x0, U, X, others_pred, q, prob: CycleProblem) -> tuple[bool, np.ndarray]:
        n = self.s.steps
        A, lo, hi = self._A, self._lo_rows, self._hi_rows
        kernels.linearize(
            x0,
            U,
            X,
            others_pred,
            prob.limit,
            self._model,
            self.dt,
            self.s.fd_step,
            self.c.circle_offset_m,
            self.s.pair_radius_m,
            self.s.max_vehicle_rows,
            *self._road,
            prob.margin,
            prob.lo,
            prob.hi,
            A,
            lo,
            hi,
        )
        x = self._solve_qp(q, A, lo, hi)
        if x is None:
            return False, U
        x = np.clip(x, prob.lo, prob.hi)
        self.last_qp = (A.copy(), lo.copy(), hi.copy(), x)
        return True, x.reshape(n, 2)

    def _solve_qp(self, q: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
        """``argmin 0.5 x'Px + q'x`` subject to ``lo <= A x <= hi`` (rows 0..n_u-1 of ``A``: the identity), or
        None where the solver found no solution (infeasible, or out of iterations): a fallback, never an
        exception."""
        if self._qp is None:
            np.minimum(hi, DAQP_INF, out=self._bu)
            np.maximum(lo, -DAQP_INF, out=self._bl)
            x, _, flag, _ = daqp.solve(self._H, q, A[self.n_u :], self._bu, self._bl, self._sense)
            return x if flag == DAQP_OPTIMAL else None
        self._qp.update(q=q, l=lo, u=hi, Ax=A[self._ax_rows, self._ax_cols])
        res = self._qp.solve(raise_error=False)
        if res.info.status_val not in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            return None
        return res.x

    def stop_path(self, xy: np.ndarray, heading: np.ndarray, curvature: np.ndarray, lookahead_s: float) -> tuple:
        """A path for :meth:`solve`'s ``stop_path``: points (N, 2) [m], heading (N,) [rad], curvature (N,)
        [1/m], steered by pure pursuit ``lookahead_s`` [s] ahead (at least MIN_LOOKAHEAD_M)."""
        from .lateral_governor import MIN_LOOKAHEAD_M

        n = len(xy)
        # writable copies: a path's read-only arrays would be another signature for numba, compiled in the
        # first control cycle instead of at start-up (kernels.warm_up)
        return (
            np.array(xy, dtype=float, order="C"),
            np.array(heading, dtype=float),
            np.resize(np.asarray(curvature, dtype=float), n),
            np.array([self.p.wheelbase, lookahead_s, MIN_LOOKAHEAD_M, self.p.delta_max]),
        )

    def brake(
        self, x0: np.ndarray, others_pred: np.ndarray, delta: float, problem: CycleProblem | None = None
    ) -> ShieldResult:
        """The fallback (braking at ``a_min``, the front wheels at ``delta`` [rad]) from ``x0``, as a result;
        for a caller that holds a stop in progress. The limits are those of ``problem`` (default: the last
        :meth:`solve`'s, :attr:`last_problem`, which must have seen the same others)."""
        x0 = np.ascontiguousarray(x0, dtype=float)
        others_pred = np.ascontiguousarray(others_pred, dtype=float)
        prob = problem or self.last_problem
        if prob is None or prob.limit.shape[0] != others_pred.shape[1]:
            prob = self.problem(x0, others_pred[0])
        return self._fallback(x0, others_pred, delta, 0, prob)

    def _fallback(self, x0, others_pred, delta: float, iterations: int, prob: CycleProblem) -> ShieldResult:
        u = np.array([float(np.clip(delta, -self.p.delta_max, self.p.delta_max)), self.p.a_min])
        U = np.empty((self.s.steps, 2))
        U[:] = u
        X, _, _, dmin = self._check(x0, U, others_pred, prob)
        return ShieldResult(u, "fallback", iterations, U, X, dmin)
