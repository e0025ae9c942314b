"""The paper's Exp. 1 on the same states: how close a checkpoint's critic and actor are to the OCP's optimum.

``python -m idc_training experiment optimality --task left --states 40 --seed 0 --out R/optimality``

GEP trains the critic to approximate the cost of each candidate path's OCP and the actor its first action (seed
paper Sec. I). This experiment checks that claim state by state. States are drawn from closed-loop episodes of
IDC (the checkpoint with the shield, as evaluated) and of the rule-based baseline, so that they are not only
states the policy steers itself into; the episodes are the evaluation's paired ones (:func:`evaluate.episode_seed`).
For every state and every candidate path, on one :func:`~idc_control.situation.build_situation` shared by both:

* Ipopt solves the OCP the checkpoint was trained on (:class:`TrainedOCPController`): the training config's
  horizon, cost weights and constraint settings, and GEP's prediction of the others (:class:`SystemModel`, own-
  route leaders braking where the config says so). From two starts, the path-following one of the MPC baseline
  and the actor's own rollout, the cheaper kept: the OCP is not convex, and where the actor's trajectory is
  feasible the optimum cannot be worse than it;
* the critic's value and the actor's first action are computed on the same observation the tracker computes
  (:func:`~idc_control.encoder.encode`, which the tracker's compiled observer is tested equal to); the
  tracker's pick is the critic's argmin, MPC's the argmin of its optimal objective (penalty included, as
  :meth:`MPCController.decide`);
* the actor is also rolled through GEP's model for the horizon (:func:`actor_rollout`): the cost the critic was
  regressed on, which splits the critic's error into regression error (critic vs rollout) and the actor's
  suboptimality (rollout vs optimum);
* on the critic's path, Ipopt solves once more with the first control fixed to the actor's: ``Q*(x, u_actor) -
  V*(x)`` says what the actor's first action costs, however far it is from Ipopt's.

Where GEP and the OCP differ, by construction: GEP penalizes violations (``rho * violation^2``, rho up to the
checkpoint's ``rho``), the OCP keeps vehicle and road constraints with an exact L1 + L2 slack penalty
(:class:`MPCSettings.slack_weight`, hard whenever feasible) and the speed limit as a hard bound; the critic's target
is the tracking cost alone (``critic_includes_penalty`` false in every shipped model), so it is compared with MPC's
``tracking_cost``. Both constrain x_1..x_{T-1}: GEP's rollout penalizes x_0..x_{T-1} (x_0 is fixed), the MPC
baseline x_1..x_T, so the controller here switches x_T's constraints off.

Writes ``DIR/summary.json`` (per task: the numbers of :func:`task_summary` and the goals), ``DIR/pairs.csv`` (a row
per state and path), ``DIR/states.json`` (per state), ``DIR/<task>_values.png`` (critic and actor-rollout cost
against MPC's cost per path) and ``DIR/<task>_actions.png`` (first-action differences against speed and distance
to the nearest vehicle); with ``--trace-steps``, ``DIR/<task>_trace.png`` and ``.json``: the same comparison along
IDC's first episode, the paper's Exp. 1 figure on IDC's own states. Results: docs/OPTIMALITY.md.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from idc_control.constraints import ConstraintSettings
from idc_control.cost import CostWeights
from idc_control.model import SystemModel
from idc_control.mpc import MPCController, MPCResult, MPCSettings, trajectory_ref_errors
from idc_control.situation import Situation, TaskContext, VehicleArrays, build_situation
from idc_control.encoder import encode
from idc_planning.path import PathArrays, stack_paths
from idc_planning.settings import from_mapping, setting

#: Vehicle slots of the last step are moved this far away [m]: no constraint on x_T (GEP's rollout has none).
FAR_M = 1e4
#: Goals of the issue: path agreement, RMS first-action differences, rank correlation, median relative error.
#: MPC cost gaps [cost units] at which the summary also counts path agreement (besides the hysteresis).
GAP_LEVELS = (1.0, 10.0)
#: States slower than this count as standing in the summary's ``by_motion`` split [m/s].
STANDING_MPS = 0.5
GOALS = {"path_agreement": 0.9, "rms_steer_rad": 0.05, "rms_accel_mps2": 0.3, "spearman": 0.9, "median_rel_error": 0.1}


@dataclass(frozen=True)
class TrainedOCP:
    """The OCP a checkpoint's GEP run optimized (from its training config)."""

    horizon: int = setting(30, ge=1, le=200, doc="rollout length T [steps of 0.1 s]")
    weights: CostWeights = setting(CostWeights(), doc="stage-cost weights")
    constraints: ConstraintSettings = setting(ConstraintSettings(), doc="circles, distances, margins, speed limit")
    own_route_decel_mps2: float = setting(0.0, ge=0.0, le=10.0, doc="own-route slots brake at this rate [m/s^2]")
    priority_accel_mps2: float = setting(0.0, ge=0.0, le=10.0, doc="priority slots speed up at this rate [m/s^2]")
    rho: float = setting(0.0, ge=0.0, doc="GEP's penalty factor when the checkpoint was saved")


def trained_ocp(meta: Mapping) -> TrainedOCP:
    """The :class:`TrainedOCP` of a checkpoint's metadata. A training key the checkpoint does not record
    (``lateral_accel_weight``, ``own_route_decel_mps2``, ``priority_accel_mps2``) did not exist when it was
    trained: its model had the paper's term, 0. ``ValueError`` naming the key for a checkpoint without a training
    config or with an invalid one."""
    from .config import TrainConfig

    training = meta.get("training")
    if not isinstance(training, Mapping):
        raise ValueError(
            "checkpoint: no training config in its metadata ('training'); the OCP it was trained on is unknown"
        )
    known = {f for f in TrainConfig.__dataclass_fields__}
    data = {k: v for k, v in training.items() if k in known}
    for key in ("lateral_accel_weight", "own_route_decel_mps2", "priority_accel_mps2"):
        data.setdefault(key, 0.0)
    cfg = from_mapping(TrainConfig, data, source="checkpoint: training")
    weights = replace(CostWeights.preset(cfg.cost_preset), w_alat=cfg.lateral_accel_weight)
    return TrainedOCP(
        cfg.horizon,
        weights,
        cfg.constraints,
        cfg.own_route_decel_mps2,
        cfg.priority_accel_mps2,
        float(meta.get("rho", cfg.rho_init)),
    )


class TrainedOCPController(MPCController):
    """The MPC baseline's Ipopt OCP with a checkpoint's training OCP: horizon, weights, constraint settings,
    GEP's prediction of the others (:meth:`SystemModel.step`), the speed limit as a bound on v_lon of
    x_1..x_{T-1} and no constraint on x_T. No warm starts (the states are unrelated)."""

    def __init__(
        self, ctx: TaskContext, paths: PathArrays, ocp: TrainedOCP, settings: MPCSettings | None = None
    ) -> None:
        settings = settings or MPCSettings(horizon=ocp.horizon, warm_start=False)
        if settings.horizon != ocp.horizon:
            raise ValueError(f"MPC horizon {settings.horizon} differs from the training horizon {ocp.horizon}")
        super().__init__(ctx, paths, ocp.weights, ocp.constraints, settings)
        self.ocp = ocp
        self.model = SystemModel(
            ctx,
            self.arrays,
            weights=ocp.weights,
            constraints=ocp.constraints,
            dt=settings.dt,
            own_route_decel_mps2=ocp.own_route_decel_mps2,
            priority_accel_mps2=ocp.priority_accel_mps2,
        )
        self._guess: tuple | None = None

    def model_prediction(self, sit: Situation) -> np.ndarray:
        """The others as GEP's rollout moves them: (T+1, M, 4), index 0 = now."""
        out = [np.asarray(sit.others, float)]
        s = sit
        zero = np.zeros(2)
        for _ in range(self.settings.horizon):
            s = self.model.step(s, zero)  # the others' step does not depend on the ego's control
            out.append(np.asarray(s.others, float))
        return np.stack(out)

    def predict_others(self, sit: Situation) -> np.ndarray:
        """:meth:`model_prediction` with the last step's slots far away: the OCP's vehicle constraints of x_T off."""
        out = self.model_prediction(sit)
        out[-1, :, :2] = FAR_M
        return out

    def _road_flags(self, X: np.ndarray) -> np.ndarray:
        flags = super()._road_flags(X)
        flags[:, -1] = 0.0  # no road constraint on x_T
        return flags

    def _cold_guess(self, pb, x0, s0, dphi0):
        return self._guess if self._guess is not None else super()._cold_guess(pb, x0, s0, dphi0)

    def _speed_bounds(self, pb, v0: float) -> None:
        """v_lon of x_1..x_{T-1} at most the speed limit, or what braking from ``v0`` [m/s] reaches."""
        T, dt, a_min = self.settings.horizon, self.settings.dt, self.vehicle.a_min
        ub = pb.ubx[: pb.nx].reshape(T, 6)  # a view
        reach = v0 + a_min * dt * np.arange(1, T + 1)
        ub[:, 2] = np.maximum(self.ocp.constraints.speed_limit_mps, reach)
        ub[-1, 2] = np.inf

    def guess_from(self, sit: Situation, x_seq: np.ndarray, u_seq: np.ndarray) -> tuple:
        """An Ipopt start (X, U, S, slacks) from a trajectory ``x_seq`` (T+1, 6) with ``x_seq[0]`` the state and
        its controls ``u_seq`` (T, 2): the path foot of x_1..x_{T-1} from :func:`trajectory_ref_errors`."""
        T, M = self.settings.horizon, self.ctx.layout.n_slots
        X = np.asarray(x_seq[1:], float)
        _, _, _, q = trajectory_ref_errors(X[:-1], self.arrays, int(sit.path_index))
        return X, np.asarray(u_seq, float), np.asarray(q.s, float), np.zeros((T, M)), np.zeros(T)

    def solve_with_first(self, sit: Situation, u0: np.ndarray, start: tuple | None = None) -> MPCResult:
        """:meth:`solve` with the first control fixed to ``u0`` (2,) [rad, m/s^2], clipped to the actuator limits
        and to the braking that stops the ego (:func:`realized_accel`): the optimal cost after that first action,
        Q*(x, u0)."""
        pb = self.problems[int(sit.path_index)]
        p, ego = self.vehicle, np.asarray(sit.ego, float)
        u = np.array(
            [
                np.clip(u0[0], -p.delta_max, p.delta_max),
                np.clip(realized_accel(np.asarray(u0[1], float), ego), p.a_min, p.a_max),
            ],
            float,
        )
        lbx, ubx = pb.lbx, pb.ubx
        pb.lbx, pb.ubx = lbx.copy(), ubx.copy()
        pb.lbx[pb.nx : pb.nx + 2] = pb.ubx[pb.nx : pb.nx + 2] = u  # u_0 leads vec(U)
        try:
            return self.solve(sit, start)
        finally:
            pb.lbx, pb.ubx = lbx, ubx

    def solve(self, sit: Situation, start: tuple | None = None) -> MPCResult:
        """Solve from the path-following start (and full braking where it needs slack); with ``start`` (see
        :meth:`guess_from`) also from there, keeping the solution of the lower objective among the successful."""
        pb = self.problems[int(sit.path_index)]
        self._speed_bounds(pb, float(sit.ego[2]))
        pb.prev_z = None
        best = super().solve(sit)
        if start is not None:
            self._guess = start
            try:
                pb.prev_z = None
                alt = super().solve(sit)
            finally:
                self._guess = None
            if alt.success and (not best.success or alt.cost < best.cost):
                alt.solve_time_s += best.solve_time_s
                alt.iterations += best.iterations
                return alt
            best.solve_time_s += alt.solve_time_s
            best.iterations += alt.iterations
        return best


# ----------------------------------------------------------------------------------------------- per state


@dataclass
class Rollout:
    """The actor rolled through GEP's model from a batch of situations (B = candidates)."""

    x_seq: np.ndarray  # (B, T+1, 6) ego states, x_seq[:, 0] = the state
    u_seq: np.ndarray  # (B, T, 2) physical controls [rad, m/s^2]
    cost: np.ndarray  # (B,) sum of the stage costs of x_0..x_{T-1}: the critic's regression target
    penalty: np.ndarray  # (B,) sum of the vehicle and road (speed limit included) penalties of x_0..x_{T-1}


def actor_rollout(
    model: SystemModel, ctx: TaskContext, arrays: PathArrays, actor, scaling, sit: Situation, horizon: int
) -> Rollout:
    """The rollout GEP trains on (:meth:`GEPLearner._steps`), in numpy: observe, act, stage terms, step."""
    xs, us, cost, pen = [np.asarray(sit.ego, float)], [], 0.0, 0.0
    for _ in range(horizon):
        ref = model.ref(sit)
        u = scaling.to_physical(actor(encode(ctx, sit, arrays, ref)))
        t = model.terms(sit, u, ref)
        cost, pen = cost + t.cost, pen + t.veh_penalty + t.road_penalty
        sit = model.step(sit, u)
        xs.append(np.asarray(sit.ego, float))
        us.append(np.asarray(u, float))
    return Rollout(np.stack(xs, -2), np.stack(us, -2), np.asarray(cost, float), np.asarray(pen, float))


def stack_situations(sits: Sequence[Situation]) -> Situation:
    """One batched :class:`Situation` (B = len(sits)) of single ones."""
    return Situation(
        *(
            np.stack([np.asarray(getattr(s, f)) for s in sits])
            for f in ("ego", "others", "curvature", "path_index", "segment")
        )
    )


def nearest_vehicle_m(ego: np.ndarray, vehicles: VehicleArrays) -> float:
    """Centre distance [m] from the ego to the nearest real vehicle (inf: none)."""
    if not len(vehicles):
        return math.inf
    return float(np.min(np.hypot(np.asarray(vehicles.x) - ego[0], np.asarray(vehicles.y) - ego[1])))


def _gap(costs: np.ndarray) -> float:
    """Second-lowest minus lowest of ``costs`` (inf with fewer than two finite)."""
    c = np.sort(costs[np.isfinite(costs)])
    return float(c[1] - c[0]) if len(c) > 1 else math.inf


class StateComparer:
    """Everything one state's comparison needs, built once per task: the checkpoint's policy and context, the
    candidate paths, GEP's model and the OCP's Ipopt problems."""

    def __init__(self, scenario, task: str, checkpoint: str, mpc_settings: MPCSettings | None = None) -> None:
        from idc_control.checkpoint import checked_policy, read_checkpoint
        from idc_control.tracker import encoder_settings_of
        from idc_control.vehicle import ActionScaling
        from idc_planning.planner import pregenerated_paths

        data = read_checkpoint(checkpoint)
        self.ctx = TaskContext(scenario, task, encoder_settings_of(data["meta"], str(checkpoint)))
        self.policy = checked_policy(data, self.ctx, str(checkpoint))
        meta = self.policy.meta
        self.scaling = ActionScaling(tuple(meta["action_scale"]), tuple(meta["action_offset"]))
        self.ocp = trained_ocp(meta)
        self.paths = pregenerated_paths(scenario, task)
        self.arrays = stack_paths(self.paths)
        self.mpc = TrainedOCPController(self.ctx, self.arrays, self.ocp, mpc_settings)

    def compare(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> dict:
        """MPC against critic and actor on every candidate of one state (see the module doc); plain data."""
        ego = np.asarray(ego, float)
        ctx, K = self.ctx, len(self.paths)
        sits = [build_situation(ctx, ego, vehicles, lights, self.arrays, path_index=k) for k in range(K)]
        batch = stack_situations(sits)
        obs = encode(ctx, batch, self.arrays)
        values = np.asarray(self.policy.critic_np(obs), float).reshape(K)
        actor_u = self.scaling.to_physical(self.policy.actor_np(obs))
        roll = actor_rollout(
            self.mpc.model, ctx, self.arrays, self.policy.actor_np, self.scaling, batch, self.ocp.horizon
        )
        res = [self.mpc.solve(s, self.mpc.guess_from(s, roll.x_seq[k], roll.u_seq[k])) for k, s in enumerate(sits)]
        ok = np.array([r.success for r in res])
        cost = np.array([r.cost if r.success else math.inf for r in res])
        pick = int(np.argmin(cost)) if ok.any() else -1
        c = int(np.argmin(values))  # the tracker's path: what its actor's first action costs there, Q* - V*
        q = self.mpc.solve_with_first(sits[c], actor_u[c], self.mpc.guess_from(sits[c], roll.x_seq[c], roll.u_seq[c]))
        regret = q.cost - res[c].cost if q.success and res[c].success else math.nan
        return {
            "ego": ego.tolist(),
            "light": lights.get(ctx.signal_group, "red"),
            "in_junction": bool(ctx.scenario.in_junction(ego[None, :2])[0]),
            "nearest_m": nearest_vehicle_m(ego, vehicles),
            "paths": [p.id for p in self.paths],
            "mpc_cost": cost.tolist(),
            "mpc_tracking": [r.tracking_cost for r in res],
            "mpc_success": ok.tolist(),
            "mpc_slack_m": [r.max_slack_m for r in res],
            "mpc_u0": [r.u0.tolist() for r in res],
            "mpc_status": [r.status for r in res],
            "mpc_solve_s": [r.solve_time_s for r in res],
            "critic": values.tolist(),
            "actor_u0": np.asarray(actor_u, float).tolist(),
            "rollout_cost": roll.cost.tolist(),
            "rollout_penalty": roll.penalty.tolist(),
            "first_action_regret": regret,
            "mpc_pick": pick,
            "critic_pick": c,
            "mpc_gap": _gap(cost),
            "critic_gap": _gap(values),
        }


# ----------------------------------------------------------------------------------------------- states


@dataclass
class DrawnState:
    """A controller's input at one step of a closed-loop episode."""

    source: str  # the controller that drove the episode
    episode: int
    step: int
    ego: np.ndarray  # (6,)
    vehicles: VehicleArrays
    lights: dict
    chosen: int = -1  # the path the controller followed (the tracker's, with its hysteresis)
    action: np.ndarray | None = None  # (2,) the controller's own action [rad, m/s^2], before shield and governor


class _Recording:
    """Wraps a controller (tracker interface): records every step's inputs, passes everything on."""

    def __init__(self, controller, source: str) -> None:
        self.c, self.source, self.episode, self.step_index = controller, source, 0, 0
        self.states: list[DrawnState] = []

    def __getattr__(self, name):
        return getattr(self.c, name)

    def reset(self) -> None:
        self.step_index = 0
        self.c.reset()

    def step(self, ego, vehicles, lights):
        self.states.append(
            DrawnState(self.source, self.episode, self.step_index, np.array(ego, float), vehicles, dict(lights))
        )
        self.step_index += 1
        d = self.c.step(ego, vehicles, lights)
        self.states[-1].chosen, self.states[-1].action = int(d.chosen), np.array(d.raw_action, float)
        return d


def record_episodes(
    scenario_name: str,
    task: str,
    checkpoint: str | None,
    seed: int,
    sources: Sequence[str] = ("idc", "rule"),
    episodes: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, list[DrawnState]]:
    """Every step's inputs of each source controller's first ``episodes`` paired evaluation episodes
    (:func:`evaluate.episode_seed` of ``seed``; at most ``max_steps`` steps each, default the evaluation's)."""
    from tqdm import tqdm

    from idc_planning.planner import pregenerated_paths
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    from .config import EnvSettings
    from .env import SamplingEnv
    from .episode import run_episode
    from .evaluate import EPISODE_STEPS, EPISODE_WARM_UP_S, episode_seed, make_controller

    if episodes < 1:
        raise ValueError(f"need at least one episode per source, got {episodes}")
    scenario = load_scenario(resolve_config(scenario_name))
    task_index = scenario.task_names.index(task)
    paths = pregenerated_paths(scenario, task)
    recorded: dict[str, list[DrawnState]] = {}
    with tqdm(total=episodes * len(sources), disable=not progress, desc=f"{task}: episodes") as bar:
        for source in sources:
            rec = _Recording(make_controller(source, scenario, task, checkpoint), source)
            env = SamplingEnv(
                rec.ctx, paths, EnvSettings(warm_up_s=0.0, max_episode_steps=max_steps or EPISODE_STEPS), seed=seed
            )
            try:
                for ep in range(episodes):
                    rec.episode = ep
                    env.restart_traffic(
                        episode_seed(seed, task_index, ep), EPISODE_WARM_UP_S, phase_spread_s=scenario.cycle_s
                    )
                    log = run_episode(env, rec)
                    bar.set_postfix_str(f"{source} {ep}: {log.outcome}")
                    bar.update(1)
            finally:
                env.close()
            recorded[source] = rec.states
    return recorded


def draw_states(
    recorded: Mapping[str, Sequence[DrawnState]], n_states: int, seed: int | Sequence[int]
) -> list[DrawnState]:
    """``n_states`` of the ``recorded`` states, drawn uniformly without replacement, an equal share per source
    (in the order given), each source's in the order they were driven."""
    if n_states < 1:
        raise ValueError(f"need at least one state, got {n_states}")
    rng = np.random.default_rng(seed)
    n = len(recorded)
    drawn: list[DrawnState] = []
    for i, states in enumerate(recorded.values()):
        share = n_states // n + (i < n_states % n)
        take = rng.choice(len(states), size=min(share, len(states)), replace=False)
        drawn += [states[j] for j in sorted(take)]
    return drawn


def trace_states(recorded: Mapping[str, Sequence[DrawnState]], steps: int, every: int) -> list[DrawnState]:
    """IDC's first episode as the paper's Exp. 1 figure shows it: every ``every``-th of its first ``steps`` steps."""
    if "idc" not in recorded:
        raise ValueError("a trace follows IDC's own drive: --sources must name idc")
    return [s for s in recorded["idc"] if s.episode == 0 and s.step < steps and s.step % every == 0]


# ----------------------------------------------------------------------------------------------- solving

_COMPARER: StateComparer | None = None  # a worker process's, built once (set by _init_solver)


def _init_solver(scenario_name: str, task: str, checkpoint: str) -> None:
    global _COMPARER
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    _COMPARER = StateComparer(load_scenario(resolve_config(scenario_name)), task, checkpoint)


def _solve_one(state: DrawnState) -> dict:
    return _COMPARER.compare(state.ego, state.vehicles, state.lights)


def compare_states(
    scenario_name: str,
    task: str,
    checkpoint: str,
    states: Sequence[DrawnState],
    workers: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """:meth:`StateComparer.compare` of every state, in this process or, with ``workers``, in that many (spawned
    processes, each building the Ipopt problems once); each result carries its state's source, episode and step."""
    from tqdm import tqdm

    bar = tqdm(total=len(states), disable=not progress, desc=f"{task}: Ipopt per state and path")
    out: list[dict] = []
    try:
        if workers:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_solver, initargs=(scenario_name, task, checkpoint)) as pool:
                for r in pool.imap(_solve_one, states):
                    out.append(r)
                    bar.update(1)
        else:
            _init_solver(scenario_name, task, checkpoint)
            for s in states:
                out.append(_solve_one(s))
                bar.update(1)
    finally:
        bar.close()
    for i, (s, r) in enumerate(zip(states, out)):
        r.update(
            {
                "task": task,
                "state": i,
                "source": s.source,
                "episode": s.episode,
                "step": s.step,
                "tracker_chosen": s.chosen,
                "tracker_action": None if s.action is None else s.action.tolist(),
            }
        )
    return out


# ----------------------------------------------------------------------------------------------- summary


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def plain(value):
    """JSON-ready ``value``: non-finite floats as None (strict JSON has no inf or NaN)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return _finite_or_none(float(value))
    if isinstance(value, np.integer):
        return int(value)
    return value


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two samples (NaN with fewer than 3 or a constant one)."""
    from scipy.stats import spearmanr

    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(spearmanr(a, b).statistic)


def pairs_of(results: Sequence[dict]) -> dict[str, np.ndarray]:
    """The (state, path) pairs of per-state results as flat arrays."""

    def col(key, dtype=float, width=1):
        return (
            np.concatenate([np.asarray(r[key], dtype).reshape(len(r["paths"]), width) for r in results])
            if results
            else np.zeros((0, width), dtype)
        )

    rows = {
        k: col(k)[:, 0]
        for k in ("mpc_cost", "mpc_tracking", "mpc_slack_m", "critic", "rollout_cost", "rollout_penalty", "mpc_solve_s")
    }
    rows["success"] = col("mpc_success", bool)[:, 0]
    rows["mpc_u0"], rows["actor_u0"] = col("mpc_u0", width=2), col("actor_u0", width=2)
    rows["path"] = np.concatenate([np.arange(len(r["paths"])) for r in results]) if results else np.zeros(0, int)
    rows["picked"] = (
        np.concatenate([np.arange(len(r["paths"])) == r["mpc_pick"] for r in results]) if results else np.zeros(0, bool)
    )
    rep = lambda v: np.concatenate([np.full(len(r["paths"]), v(r)) for r in results]) if results else np.zeros(0)  # noqa: E731
    rows["ego"] = (
        np.concatenate([np.tile(np.asarray(r["ego"], float), (len(r["paths"]), 1)) for r in results])
        if results
        else np.zeros((0, 6))
    )
    rows["speed"] = rows["ego"][:, 2]
    rows["nearest_m"] = rep(lambda r: r["nearest_m"] if r["nearest_m"] is not None else math.inf)
    rows["source"] = rep(lambda r: r["source"]) if results else np.zeros(0, str)
    rows["nearest_m"] = rows["nearest_m"].astype(float)
    return rows


def realized_accel(a: np.ndarray, ego: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """The longitudinal acceleration [m/s^2] that commanding ``a`` (...,) realizes from ``ego`` (..., 6) in one
    step of F_ego, whose speed stops at 0: at most the braking that brings the ego to a standstill."""
    return np.maximum(a, -ego[..., 2] / dt - ego[..., 3] * ego[..., 5])


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else math.nan


def task_summary(results: Sequence[dict], hysteresis: float, slack_tolerance_m: float = 1e-3) -> dict:
    """The comparison's numbers over per-state results (:meth:`StateComparer.compare`):

    * ``path_agreement``: the critic's pick equals MPC's on the states where MPC's two best objectives differ by
      more than ``hysteresis`` (``clear_states`` of them); ``path_agreement_all`` on every state,
      ``path_agreement_gap_<g>`` where they differ by more than each of :data:`GAP_LEVELS` (``states_gap_<g>``);
    * ``rms_steer_rad`` / ``rms_accel_mps2``: actor minus MPC first action over every (state, path) pair with a
      successful solve; ``*_picked`` on MPC's pick only; ``rms_accel_realized_mps2`` of the accelerations the
      ego model realizes (:func:`realized_accel`: any braking at a standstill is the same standstill);
    * ``spearman`` and ``median_rel_error`` (``|V - J*| / J*``) of the critic value V against MPC's tracking cost
      J*, over the same pairs; ``median_abs_error`` [cost units];
    * ``critic_vs_rollout_*``: the critic against the actor's own rollout cost (its regression target), and
      ``rollout_excess_median`` = median of (rollout cost - J*) / J*: the actor's suboptimality on the OCP;
    * ``regret_*``: :func:`regret_stats`.
    """
    p = pairs_of(results)
    ok = p["success"]
    gaps = np.array([r["mpc_gap"] if r["mpc_gap"] is not None else math.inf for r in results])
    agree = np.array([r["critic_pick"] == r["mpc_pick"] for r in results], bool)
    clear = (gaps > hysteresis) & np.isfinite(gaps)
    d = p["actor_u0"][ok] - p["mpc_u0"][ok]
    d_real = realized_accel(p["actor_u0"][ok, 1], p["ego"][ok]) - realized_accel(p["mpc_u0"][ok, 1], p["ego"][ok])
    dp = p["actor_u0"][ok & p["picked"]] - p["mpc_u0"][ok & p["picked"]]
    J, V, R = p["mpc_tracking"][ok], p["critic"][ok], p["rollout_cost"][ok]
    tiny = 1e-9  # J* of a state on the path at its speed is ~1e-9: relative errors divide by at least this
    return {
        "states": len(results),
        "pairs": int(len(ok)),
        "solve_failures": int((~ok).sum()),
        "slack_pairs": int((ok & (p["mpc_slack_m"] > slack_tolerance_m)).sum()),
        "clear_states": int(clear.sum()),
        "path_agreement": float(agree[clear].mean()) if clear.any() else math.nan,
        "path_agreement_all": float(agree.mean()) if len(agree) else math.nan,
        # the same where MPC's gap exceeds the critic's typical error, not only the hysteresis
        **{
            f"path_agreement_gap_{g:g}": float(agree[gaps > g].mean()) if (gaps > g).any() else math.nan
            for g in GAP_LEVELS
        },
        **{f"states_gap_{g:g}": int((gaps > g).sum()) for g in GAP_LEVELS},
        "rms_steer_rad": _rms(d[:, 0]),
        "rms_accel_mps2": _rms(d[:, 1]),
        "rms_accel_realized_mps2": _rms(d_real),
        "rms_steer_picked_rad": _rms(dp[:, 0]),
        "rms_accel_picked_mps2": _rms(dp[:, 1]),
        "spearman": spearman(V, J),
        "median_rel_error": float(np.median(np.abs(V - J) / np.maximum(J, tiny))) if len(J) else math.nan,
        "median_abs_error": float(np.median(np.abs(V - J))) if len(J) else math.nan,
        "critic_vs_rollout_spearman": spearman(V, R),
        "critic_vs_rollout_median_rel_error": float(np.median(np.abs(V - R) / np.maximum(R, tiny)))
        if len(R)
        else math.nan,
        "rollout_excess_median": float(np.median((R - J) / np.maximum(J, tiny))) if len(J) else math.nan,
        "rollout_penalty_pairs": int((p["rollout_penalty"][ok] > 0).sum()),
        **regret_stats(results),
        "solve_s_p50": float(np.median(p["mpc_solve_s"])) if len(ok) else math.nan,
        "solve_s_max": float(np.max(p["mpc_solve_s"])) if len(ok) else math.nan,
    }


def regret_stats(results: Sequence[dict]) -> dict:
    """What the actor's first action costs on the critic's path: ``Q*(x, u_actor) - V*(x)`` (the optimal cost
    with the first action fixed to the actor's, minus the optimum), median and 90 % quantile [cost units], and
    the median relative to V*. Small where the first action hardly matters (a flat optimum)."""
    reg, base = [], []
    for r in results:
        x = r.get("first_action_regret")
        if x is not None and math.isfinite(x):
            reg.append(x)
            base.append(r["mpc_cost"][r["critic_pick"]])
    reg_a, base_a = np.asarray(reg, float), np.asarray(base, float)
    if not len(reg_a):
        return {"regret_median": math.nan, "regret_p90": math.nan, "regret_rel_median": math.nan}
    return {
        "regret_median": float(np.median(reg_a)),
        "regret_p90": float(np.percentile(reg_a, 90)),
        "regret_rel_median": float(np.median(reg_a / np.maximum(base_a, 1e-9))),
    }


def goals_of(summary: dict) -> dict:
    """The issue's goals against :func:`task_summary`: value, target, met (None: not measurable)."""

    def goal(key, at_least):
        v, t = summary.get(key), GOALS[key]
        met = None if v is None or not math.isfinite(v) else (v >= t if at_least else v <= t)
        return {"value": v, "target": t, "met": met}

    return {
        "path_agreement": goal("path_agreement", True),
        "rms_steer_rad": goal("rms_steer_rad", False),
        "rms_accel_mps2": goal("rms_accel_mps2", False),
        "spearman": goal("spearman", True),
        "median_rel_error": goal("median_rel_error", False),
    }


# ----------------------------------------------------------------------------------------------- outputs

CSV_COLUMNS = (
    "task",
    "state",
    "source",
    "episode",
    "step",
    "speed_mps",
    "nearest_m",
    "light",
    "in_junction",
    "path",
    "path_id",
    "mpc_success",
    "mpc_cost",
    "mpc_tracking",
    "mpc_slack_m",
    "critic",
    "rollout_cost",
    "rollout_penalty",
    "mpc_steer_rad",
    "mpc_accel_mps2",
    "actor_steer_rad",
    "actor_accel_mps2",
    "mpc_pick",
    "critic_pick",
    "mpc_gap",
    "critic_gap",
    "mpc_solve_s",
)


def write_pairs_csv(results: Sequence[dict], path: Path) -> Path:
    """A row per (state, path) of per-state results."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in results:
            for k, pid in enumerate(r["paths"]):
                w.writerow(
                    [
                        r["task"],
                        r["state"],
                        r["source"],
                        r["episode"],
                        r["step"],
                        r["ego"][2],
                        r["nearest_m"],
                        r["light"],
                        r["in_junction"],
                        k,
                        pid,
                        r["mpc_success"][k],
                        r["mpc_cost"][k],
                        r["mpc_tracking"][k],
                        r["mpc_slack_m"][k],
                        r["critic"][k],
                        r["rollout_cost"][k],
                        r["rollout_penalty"][k],
                        *r["mpc_u0"][k],
                        *r["actor_u0"][k],
                        r["mpc_pick"],
                        r["critic_pick"],
                        r["mpc_gap"],
                        r["critic_gap"],
                        r["mpc_solve_s"][k],
                    ]
                )
    return path


def _pyplot():
    """matplotlib's pyplot on the Agg backend (files only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path, title: str) -> Path:
    import matplotlib.pyplot as plt

    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_values(results: Sequence[dict], out: Path, title: str) -> Path:
    """Critic value and actor-rollout cost against MPC's optimal tracking cost, a colour per path (log axes)."""
    plt = _pyplot()
    p = pairs_of(results)
    ok = p["success"]
    floor = 1e-3
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    names = results[0]["paths"] if results else []
    for ax, key, label in ((axes[0], "critic", "critic value V"), (axes[1], "rollout_cost", "actor rollout cost")):
        for k, name in enumerate(names):
            m = ok & (p["path"] == k)
            ax.scatter(
                np.maximum(p["mpc_tracking"][m], floor), np.maximum(p[key][m], floor), s=12, alpha=0.7, label=name
            )
        hi = max(floor * 10, float(np.nanmax(np.concatenate([p["mpc_tracking"][ok], p[key][ok], [floor]]))))
        ax.plot([floor, hi], [floor, hi], "k--", lw=0.8, label="equal")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"MPC optimal tracking cost J* (floored at {floor:g})")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    return _save(fig, out, title)


def plot_actions(results: Sequence[dict], out: Path, title: str, far_m: float = 60.0) -> Path:
    """Actor minus MPC first action (steering, acceleration) against speed and distance to the nearest vehicle
    (none, or farther than ``far_m``: drawn at ``far_m``), a marker per source controller."""
    plt = _pyplot()
    p = pairs_of(results)
    ok = p["success"]
    d = p["actor_u0"] - p["mpc_u0"]
    near = np.minimum(p["nearest_m"], far_m)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey="row")
    for src, marker in (("idc", "o"), ("rule", "^")):
        m = ok & (p["source"] == src)
        for i, label in ((0, "steering: actor - MPC [rad]"), (1, "acceleration: actor - MPC [m/s^2]")):
            axes[i, 0].scatter(p["speed"][m], d[m, i], s=12, marker=marker, alpha=0.6, label=f"{src} states")
            axes[i, 1].scatter(near[m], d[m, i], s=12, marker=marker, alpha=0.6, label=f"{src} states")
            axes[i, 0].set_ylabel(label)
    for ax in axes.flat:
        ax.axhline(0.0, color="k", lw=0.8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[1, 0].set_xlabel("ego speed [m/s]")
    axes[1, 1].set_xlabel(f"distance to the nearest vehicle [m] (>= {far_m:g}: none that near)")
    return _save(fig, out, title)


def plot_trace(results: Sequence[dict], out: Path, title: str) -> Path:
    """The paper's Fig. 6 a-c on one drive's states: steering and acceleration of the tracker's actor (on the
    path it followed) and of Ipopt (on its cheapest path), the path each picks, and the critic's value against
    MPC's optimal tracking cost on the tracker's path."""
    plt = _pyplot()
    t = np.array([r["step"] for r in results]) * 0.1
    k = [max(r["tracker_chosen"], 0) for r in results]
    m = [max(r["mpc_pick"], 0) for r in results]
    actor = np.array([r["tracker_action"] for r in results], float)
    mpc = np.array([r["mpc_u0"][j] for r, j in zip(results, m)], float)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for i, ax, label in ((0, axes[0, 0], "(a) front wheel angle [rad]"), (1, axes[0, 1], "(b) acceleration [m/s^2]")):
        ax.plot(t, actor[:, i], label="IDC actor (tracker's path)")
        ax.plot(t, mpc[:, i], label="Ipopt (its cheapest path)")
        ax.set_ylabel(label)
    axes[1, 0].step(t, k, where="post", label="IDC (critic, hysteresis)")
    axes[1, 0].step(t, m, where="post", ls="--", label="Ipopt")
    axes[1, 0].set_ylabel("(c) chosen path")
    axes[1, 0].yaxis.get_major_locator().set_params(integer=True)
    axes[1, 1].plot(t, [r["critic"][j] for r, j in zip(results, k)], label="critic value")
    axes[1, 1].plot(t, [r["mpc_tracking"][j] for r, j in zip(results, k)], label="Ipopt optimal cost J*")
    axes[1, 1].plot(t, [r["rollout_cost"][j] for r, j in zip(results, k)], ":", label="actor rollout cost")
    axes[1, 1].set_ylabel("(d) cost of the tracker's path")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    return _save(fig, out, title)


# ----------------------------------------------------------------------------------------------- experiment


@dataclass(frozen=True)
class OptimalitySettings:
    """What the same-state comparison draws and how it compares."""

    states: int = setting(40, ge=1, le=100000, doc="states per task")
    episodes: int = setting(2, ge=1, le=1000, doc="closed-loop episodes per source controller and task")
    max_steps: int = setting(1200, ge=10, doc="episode step limit [steps of 0.1 s] (the evaluation's)")
    sources: tuple[str, ...] = setting(("idc", "rule"), doc="controllers whose episodes give the states")
    hysteresis: float = setting(
        0.1,
        ge=0.0,
        doc="path-switch hysteresis of the tracker [cost units]: MPC's two "
        "best paths must differ by more for a clear decision",
    )
    trace_steps: int = setting(
        0,
        ge=0,
        doc="also compare along IDC's first episode, its first this many steps (the paper's Exp. 1 figure; 0: off)",
    )
    trace_every: int = setting(5, ge=1, doc="every this many steps of the trace")


def run_optimality(
    scenario: str,
    tasks: Sequence[str],
    seed: int,
    out: Path,
    settings: OptimalitySettings,
    checkpoint: str | None = None,
    workers: int | None = None,
    command: str = "",
    progress: bool = True,
) -> dict:
    """Draw, compare, summarize per task; writes summary.json, states.json, pairs.csv and the plots to ``out``."""
    from idc_control.checkpoint import read_meta, shipped_model

    from .experiments import _load_scenario, meta

    if checkpoint is not None and len(tasks) > 1:
        raise ValueError("--checkpoint is one task's model: give one --task with it")
    sc = _load_scenario(scenario, tasks)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "meta": meta(command),
        "scenario": scenario,
        "seed": seed,
        "settings": asdict(settings),
        "goals": GOALS,
        "tasks": {},
    }
    everything: list[dict] = []
    for task in tasks:
        ckpt = checkpoint or str(shipped_model(task))
        recorded = record_episodes(
            scenario, task, ckpt, seed, settings.sources, settings.episodes, settings.max_steps, progress
        )
        task_seed = (seed, sc.task_names.index(task))
        results = compare_states(
            scenario, task, ckpt, draw_states(recorded, settings.states, task_seed), workers, progress
        )
        everything += results
        s = task_summary(results, settings.hysteresis)
        by_source = {
            src: task_summary([r for r in results if r["source"] == src], settings.hysteresis)
            for src in settings.sources
        }
        standing = [r["ego"][2] < STANDING_MPS for r in results]
        by_motion = {
            name: task_summary([r for r, st in zip(results, standing) if st == want], settings.hysteresis)
            for name, want in (("standing", True), ("moving", False))
        }
        ocp = trained_ocp(read_meta(ckpt))
        title = (
            f"{task}: {len(results)} states ({', '.join(settings.sources)} episodes, seed {seed}), "
            f"OCP of {Path(ckpt).name} (T = {ocp.horizon})"
        )
        figures = [
            plot_values(results, out / f"{task}_values.png", title).name,
            plot_actions(results, out / f"{task}_actions.png", title).name,
        ]
        summary["tasks"][task] = {
            "checkpoint": ckpt,
            "ocp": asdict(ocp),
            **s,
            "by_source": by_source,
            "by_motion": by_motion,
            "goals": goals_of(s),
            "figures": figures,
        }
        if settings.trace_steps:
            trace = compare_states(
                scenario,
                task,
                ckpt,
                trace_states(recorded, settings.trace_steps, settings.trace_every),
                workers,
                progress,
            )
            (out / f"{task}_trace.json").write_text(json.dumps(plain(trace)))
            summary["tasks"][task]["trace"] = {
                **task_summary(trace, settings.hysteresis),
                "every": settings.trace_every,
                "tracker_agreement": float(np.mean([r["tracker_chosen"] == r["mpc_pick"] for r in trace])),
                "figure": plot_trace(
                    trace,
                    out / f"{task}_trace.png",
                    f"{task}: IDC's drive (episode 0, seed {seed}), every {settings.trace_every} "
                    f"steps: the tracker's action and path against Ipopt's on the same state",
                ).name,
            }
    (out / "summary.json").write_text(json.dumps(plain(summary), indent=2))
    (out / "states.json").write_text(json.dumps(plain(everything)))
    write_pairs_csv(everything, out / "pairs.csv")
    return plain(summary)


def format_table(summary: dict) -> str:
    """The per-task numbers as a markdown table."""
    rows = (
        ("states (clear decisions)", lambda t: f"{t['states']} ({t['clear_states']})"),
        ("path agreement, clear / all", lambda t: f"{_pct(t['path_agreement'])} / {_pct(t['path_agreement_all'])}"),
        (
            "path agreement, MPC gap > 1 / > 10",
            lambda t: (
                f"{_pct(t['path_agreement_gap_1'])} ({t['states_gap_1']}) / "
                f"{_pct(t['path_agreement_gap_10'])} ({t['states_gap_10']})"
            ),
        ),
        (
            "RMS steering diff [rad], all / MPC's path",
            lambda t: f"{_num(t['rms_steer_rad'], 3)} / {_num(t['rms_steer_picked_rad'], 3)}",
        ),
        (
            "RMS accel diff [m/s^2], all / MPC's path",
            lambda t: f"{_num(t['rms_accel_mps2'], 2)} / {_num(t['rms_accel_picked_mps2'], 2)}",
        ),
        ("RMS realized accel diff [m/s^2]", lambda t: _num(t["rms_accel_realized_mps2"], 2)),
        (
            "actor's first action: Q* - V* median / p90 (rel. median)",
            lambda t: f"{_num(t['regret_median'], 2)} / {_num(t['regret_p90'], 2)} ({_pct(t['regret_rel_median'])})",
        ),
        ("Spearman critic vs J*", lambda t: _num(t["spearman"], 2)),
        ("median rel. error critic vs J*", lambda t: _pct(t["median_rel_error"])),
        ("median abs. error critic vs J*", lambda t: _num(t["median_abs_error"], 2)),
        ("Spearman critic vs rollout cost", lambda t: _num(t["critic_vs_rollout_spearman"], 2)),
        ("median rel. error critic vs rollout", lambda t: _pct(t["critic_vs_rollout_median_rel_error"])),
        ("median rollout excess over J*", lambda t: _pct(t["rollout_excess_median"])),
        ("solve failures / pairs with slack", lambda t: f"{t['solve_failures']} / {t['slack_pairs']}"),
    )
    tasks = summary["tasks"]
    lines = ["| | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    lines += [f"| {label} | " + " | ".join(f(t) for t in tasks.values()) + " |" for label, f in rows]
    return "\n".join(lines) + "\n"


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def _num(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def cmd_optimality(args) -> int:
    from .experiments import _load_scenario, command_line, parse_names

    sc = _load_scenario(args.scenario, ())
    tasks = sc.task_names if args.task == "all" else parse_names(args.task, "--task", sc.task_names)
    settings = OptimalitySettings(
        states=args.states,
        episodes=args.episodes,
        max_steps=args.max_steps,
        trace_steps=args.trace_steps,
        trace_every=args.trace_every,
        sources=parse_names(args.sources, "--sources", ("idc", "idc-noshield", "rule", "mpc", "sac")),
    )
    s = run_optimality(
        args.scenario, tasks, args.seed, Path(args.out), settings, args.checkpoint, args.workers, command_line(args)
    )
    text = format_table(s)
    (Path(args.out) / "table.md").write_text(text)
    print(text)
    print(f"wrote {Path(args.out) / 'summary.json'}, states.json, pairs.csv, table.md and the plots")
    return 0


def add_optimality_parser(experiments) -> None:
    """``experiment optimality`` on the ``experiment`` subcommand's subparsers."""
    from idc_planning.resources import DEFAULT_SCENARIO

    from .evaluate import EPISODE_STEPS
    from .experiments import _int_at_least

    p = experiments.add_parser(
        "optimality",
        help="Exp. 1 on the same states: critic and actor against Ipopt's optimum of the training OCP",
        description="Draws states from closed-loop IDC and rule-based episodes and, per state and candidate path, "
        "solves the OCP the checkpoint was trained on with Ipopt; compares path picks, critic values "
        "with optimal costs and actor first actions with MPC's (summary.json, pairs.csv, plots).",
    )
    p.add_argument("--task", default="left", help="task, comma-separated tasks or 'all' (default: %(default)s)")
    p.add_argument("--states", type=_int_at_least(1), default=40, help="states per task (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="episode and draw seed (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML or name (default: %(default)s)")
    p.add_argument("--checkpoint", help="IDC checkpoint, with one task (default: config/models/<task>.pt)")
    p.add_argument(
        "--episodes",
        type=_int_at_least(1),
        default=2,
        help="episodes per source controller and task (default: %(default)s)",
    )
    p.add_argument(
        "--max-steps",
        type=_int_at_least(10),
        default=EPISODE_STEPS,
        help="episode step limit, 0.1 s each (default: %(default)s)",
    )
    p.add_argument(
        "--sources", default="idc,rule", help="controllers whose episodes give the states (default: %(default)s)"
    )
    p.add_argument(
        "--trace-steps",
        type=_int_at_least(0),
        default=0,
        help="also compare along IDC's first episode, its first this many steps: the paper's Exp. 1 "
        "figure on IDC's own states, <task>_trace.png (default: %(default)s, off)",
    )
    p.add_argument(
        "--trace-every",
        type=_int_at_least(1),
        default=5,
        help="every this many steps of the trace (default: %(default)s)",
    )
    p.add_argument(
        "--workers", type=_int_at_least(1), help="solve states in this many processes (default: in this process)"
    )
    p.set_defaults(func=cmd_optimality)
