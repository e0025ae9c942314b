"""MPC baseline (OCP eq. 1 with Ipopt): tracking, braking for a stopped leader, red light, path selection,
optimality sanity bound, model consistency, path errors equal to ref_errors."""

import math

import numpy as np
import pytest

from idc_control.constraints import ConstraintSettings, vehicle_distances
from idc_control.cost import CostWeights, stage_cost
from idc_control.mpc import MPCController, MPCSettings, trajectory_ref_errors
from idc_control.situation import TaskContext, VehicleArrays, build_situation
from idc_control.vehicle import ego_step

from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

GREEN, RED = {"ns": "green"}, {"ns": "red"}


@pytest.fixture(scope="module")
def crossroad():
    return load_scenario(resolve_config("crossroad"))


@pytest.fixture(scope="module")
def ctx(crossroad):
    return TaskContext(crossroad, "left")


@pytest.fixture(scope="module")
def paths(crossroad):
    return pregenerated_paths(crossroad, "left")


@pytest.fixture(scope="module")
def mpc1(ctx, paths):
    """Single-candidate controller (the closed-loop tests follow candidate 0)."""
    return MPCController(ctx, paths[:1])


@pytest.fixture(scope="module")
def mpc3(ctx, paths):
    return MPCController(ctx, paths)


def _vehicles(sc, rows):
    """rows: (route_code, x, y, heading, speed)."""
    r = np.array([sc.routes[c].index for c, *_ in rows])
    a = np.array([row[1:] for row in rows], dtype=float)
    return VehicleArrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], r)


def _closed_loop(mpc, ego, vehicles, lights, steps):
    mpc.reset()
    egos, results, sits = [ego], [], []
    for _ in range(steps):
        sit = build_situation(mpc.ctx, egos[-1], vehicles, lights, mpc.arrays, path_index=0)
        res = mpc.solve(sit)
        assert res.success, res.status
        sits.append(sit)
        results.append(res)
        egos.append(ego_step(egos[-1], res.u0, mpc.vehicle, mpc.settings.dt))
    return np.array(egos), results, sits


def test_tracks_path_and_speed_on_empty_road(mpc1):
    ego = np.array([1.875 + 0.3, -62.0, 6.0, 0.0, math.pi / 2, 0.0])  # 0.3 m right of the lead-in
    egos, results, _ = _closed_loop(mpc1, ego, VehicleArrays.empty(), GREEN, 30)
    dp, dphi, dv, _ = trajectory_ref_errors(egos, mpc1.arrays, 0)
    assert dp[0] == pytest.approx(-0.3)
    assert np.all(np.abs(dp) <= 0.31)
    assert abs(dp[-1]) < 0.02  # converged onto the path (slowly: the authors' weights price steering)
    assert np.all(np.diff(np.abs(dp)) <= 1e-4)
    assert np.all(np.abs(dphi) < 0.05)
    assert abs(dv[-1]) < 0.3  # 6 -> 8 m/s
    assert not any(r.slack_used for r in results)


def test_brakes_for_stopped_vehicle_ahead(mpc1, crossroad):
    leader = _vehicles(crossroad, [("dl", 1.875, -35.0, math.pi / 2, 0.0)])
    ego = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    egos, results, sits = _closed_loop(mpc1, ego, leader, GREEN, 45)
    others = np.stack([s.others for s in sits])  # the leader stands still: slots equal the truth
    dist = vehicle_distances(egos[1:], others, ConstraintSettings())
    assert dist.min() >= ConstraintSettings().collision_distance_m
    assert min(r.u0[1] for r in results) < -1.0  # braked
    # it creeps up to the safe distance (the speed error keeps pulling it forward), never past it
    assert egos[-1, 2] < 1.0 and np.all(np.diff(egos[10:, 2]) <= 1e-6)


def test_stops_before_the_stop_line_on_red(mpc1, ctx):
    ego = np.array([1.875, -47.0, 8.0, 0.0, math.pi / 2, 0.0])
    egos, results, sits = _closed_loop(mpc1, ego, VehicleArrays.empty(), RED, 45)
    assert sits[0].others[-2, 2] == 0.0 and sits[0].others[-2, 1] > -25.0  # virtual vehicles present
    front = egos[:, 1] + 0.5 * ctx.vehicle.length
    assert front.max() < -ctx.entry_arm.stop_line_m
    assert egos[-1, 2] < 1.0 and np.all(np.diff(egos[:, 2]) <= 1e-6)


def _on_path(path, s, speed):
    xy, h, _ = path.at_arc_length(np.array([s]))
    return np.array([xy[0, 0], xy[0, 1], speed, 0.0, h[0], 0.0])


def test_follows_the_cheapest_candidate(mpc3, paths, crossroad):
    ego = _on_path(paths[0], paths[0].length - 40.0 - 25.0, 8.0)  # in the junction, on candidate 0
    mpc3.reset()
    d = mpc3.decide(ego, VehicleArrays.empty(), GREEN)
    assert all(r.success for r in d.results)
    np.testing.assert_allclose(d.costs, [r.cost for r in d.results])
    assert d.chosen == int(np.argmin(d.costs)) == 0
    np.testing.assert_array_equal(d.u0, d.results[0].u0)
    # a vehicle standing on candidate 0 20 m ahead makes another candidate the cheapest
    b = _on_path(paths[0], paths[0].length - 40.0 - 5.0, 0.0)
    blocker = _vehicles(crossroad, [("ul", b[0], b[1], b[4], 0.0)])
    mpc3.reset()
    d = mpc3.decide(ego, blocker, GREEN)
    assert d.chosen == int(np.argmin(d.costs)) != 0
    assert not d.results[d.chosen].slack_used


def test_optimum_bounds_model_consistency_and_path_errors(mpc3, paths, ctx):
    w = CostWeights()
    # in the left turn, off the path by 0.4 m and 0.05 rad, slower than expected
    base = _on_path(paths[1], 60.0, 5.0)
    ego = base + np.array([-0.4 * math.sin(base[4]), 0.4 * math.cos(base[4]), 0.0, 0.0, 0.05, 0.0])
    sit = build_situation(ctx, ego, VehicleArrays.empty(), GREEN, mpc3.arrays, path_index=1)
    mpc3.reset()
    res = mpc3.solve(sit)
    assert res.success and not res.slack_used
    T = mpc3.settings.horizon
    assert res.x_seq.shape == (T + 1, 6) and res.u_seq.shape == (T, 2)
    # the predicted states are F_ego applied to the controls
    x = res.x_seq[0]
    for i in range(T):
        x = ego_step(x, res.u_seq[i], ctx.vehicle, 0.1)
        np.testing.assert_allclose(res.x_seq[i + 1], x, atol=1e-6)
    assert np.all(np.abs(res.u_seq[:, 0]) <= ctx.vehicle.delta_max + 1e-8)
    assert np.all((res.u_seq[:, 1] >= ctx.vehicle.a_min - 1e-8) & (res.u_seq[:, 1] <= ctx.vehicle.a_max + 1e-8))
    # the OCP's path errors are those of ref_errors on the solution, and J is the sum of stage costs
    dp, dphi, dv, _ = trajectory_ref_errors(res.x_seq[:T], mpc3.arrays, 1)
    assert dp[0] == pytest.approx(0.4, abs=1e-6)
    np.testing.assert_allclose(res.ref, np.stack([dp, dphi, dv], -1), atol=1e-4)
    j = stage_cost(res.x_seq[:T], res.u_seq, dp, dphi, dv, w).sum()
    assert res.tracking_cost == pytest.approx(j, rel=1e-4)
    assert res.cost == pytest.approx(res.tracking_cost, abs=1e-3)  # no slack
    # sanity bound: not worse than rolling zero steer / zero acceleration
    xs = [ego]
    for _ in range(T - 1):
        xs.append(ego_step(xs[-1], np.zeros(2), ctx.vehicle, 0.1))
    xs = np.array(xs)
    dp0, dphi0, dv0, _ = trajectory_ref_errors(xs, mpc3.arrays, 1)
    j_zero = stage_cost(xs, np.zeros((T, 2)), dp0, dphi0, dv0, w).sum()
    assert res.cost <= j_zero


def test_slack_reports_an_unavoidable_violation(ctx, paths, crossroad):
    mpc = MPCController(ctx, paths[:1], settings=MPCSettings(horizon=10))
    ego = np.array([1.875, -50.0, 8.0, 0.0, math.pi / 2, 0.0])
    close = _vehicles(crossroad, [("dl", 1.875, -42.5, math.pi / 2, 0.0)])  # 7.5 m ahead at 8 m/s
    res = mpc.solve(build_situation(ctx, ego, close, GREEN, mpc.arrays, path_index=0))
    assert res.success and res.slack_used and res.max_slack_m > 0.1
    assert res.u0[1] == pytest.approx(ctx.vehicle.a_min, abs=0.05)  # full braking (or swerving) still
    far = mpc.solve(build_situation(ctx, ego, VehicleArrays.empty(), GREEN, mpc.arrays, path_index=0))
    assert far.success and not far.slack_used


def test_hard_constraints_give_the_soft_optimum_when_feasible(ctx, paths, crossroad):
    leader = _vehicles(crossroad, [("dl", 1.875, -36.0, math.pi / 2, 0.0)])  # constraint active in the horizon
    ego = np.array([1.875, -55.0, 8.0, 0.0, math.pi / 2, 0.0])
    out = []
    for soft in (True, False):
        mpc = MPCController(ctx, paths[:1], settings=MPCSettings(soft_constraints=soft, warm_start=False))
        out.append(mpc.solve(build_situation(ctx, ego, leader, GREEN, mpc.arrays, path_index=0)))
    assert all(r.success and not r.slack_used for r in out)
    assert out[1].max_slack_m == 0.0
    # the same optimum to Ipopt's tolerance: the controls agree to 1e-2 (5e-3 held on one CPU, not on another:
    # a flat direction of the objective), the cost to 1e-4
    np.testing.assert_allclose(out[0].u_seq, out[1].u_seq, atol=1e-2)
    assert out[0].cost == pytest.approx(out[1].cost, rel=1e-4) and out[0].cost > 1.0


def test_polyline_reference_option(ctx, paths):
    """path_interpolation='linear' (the exact polyline of ref_errors) solves the same OCP."""
    base = _on_path(paths[0], 50.0, 6.0)
    ego = base + np.array([0.0, 0.0, 0.0, 0.0, 0.03, 0.0])
    out = []
    for kind in ("bspline", "linear"):
        mpc = MPCController(ctx, paths[:1], settings=MPCSettings(path_interpolation=kind))
        out.append(mpc.solve(build_situation(ctx, ego, VehicleArrays.empty(), GREEN, mpc.arrays, path_index=0)))
    assert all(r.success for r in out)
    dp, dphi, dv, _ = trajectory_ref_errors(out[1].x_seq[:-1], mpc.arrays, 0)
    np.testing.assert_allclose(out[1].ref, np.stack([dp, dphi, dv], -1), atol=1e-4)
    assert out[0].cost == pytest.approx(out[1].cost, rel=1e-3)


def test_lateral_acceleration_weight_enters_the_ocp_and_the_stage_cost(ctx, paths):
    from dataclasses import replace

    # stage cost by hand: v_lon 6 m/s, omega 0.5 rad/s, no errors or controls -> w_omega 0.25 + w_alat 9
    w = replace(CostWeights(), w_alat=0.1)
    ego = np.array([0.0, 0.0, 6.0, 0.0, 0.0, 0.5])
    assert float(stage_cost(ego, np.zeros(2), 0.0, 0.0, 0.0, w)) == pytest.approx(0.02 * 0.25 + 0.1 * 9.0)
    # the MPC's objective is the same sum, and the weight slows it through the turn
    mpc_w = MPCController(ctx, paths[1:2], weights=w, settings=MPCSettings(horizon=15))
    mpc_0 = MPCController(ctx, paths[1:2], settings=MPCSettings(horizon=15))
    start = _on_path(paths[1], 62.0, 8.0)  # entering the turn at 8 m/s
    sits = [build_situation(ctx, start, VehicleArrays.empty(), GREEN, m.arrays, path_index=0) for m in (mpc_w, mpc_0)]
    res_w, res_0 = mpc_w.solve(sits[0]), mpc_0.solve(sits[1])
    assert res_w.success and res_0.success
    dp, dphi, dv, _ = trajectory_ref_errors(res_w.x_seq[:15], mpc_w.arrays, 0)
    assert res_w.tracking_cost == pytest.approx(
        stage_cost(res_w.x_seq[:15], res_w.u_seq, dp, dphi, dv, w).sum(), rel=1e-4
    )
    assert res_w.u_seq[:, 1].mean() < res_0.u_seq[:, 1].mean()
