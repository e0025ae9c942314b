"""Property tests of the QP shield and fuzzed tracker inputs (hypothesis)."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from idc_control.checkpoint import Policy
from idc_control.constraints import RoadBounds
from idc_control.networks import Actor, Critic, NumpyMLP
from idc_control.shield import SafetyShield, ShieldSettings
from idc_control.situation import TaskContext, VehicleArrays
from idc_control.tracker import Tracker, TrackerSettings
from idc_control.vehicle import ActionScaling, VehicleParams
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))
P = VehicleParams()
SHIELD = SafetyShield(P, RoadBounds.for_task(SC, "left"))
SOLVERS = ("daqp", "osqp")
SHIELDS = {
    name: SafetyShield(P, RoadBounds.for_task(SC, "left"), settings=ShieldSettings(solver=name)) for name in SOLVERS
}
PAPER = replace(ShieldSettings(), stopping_tail_s=0.0)  # the paper's shield: the horizon alone
HORIZON_ONLY = {
    name: SafetyShield(P, RoadBounds.for_task(SC, "left"), settings=replace(PAPER, solver=name)) for name in SOLVERS
}  # for tests of the horizon's QP and check by themselves
each_solver = pytest.mark.parametrize("solver", SOLVERS)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ego_st = st.tuples(
    st.floats(0.5, 3.5), st.floats(-60, -30), st.floats(0.0, 9.0), st.floats(math.pi / 2 - 0.15, math.pi / 2 + 0.15)
)
other_st = st.tuples(st.floats(-8, 8), st.floats(3, 25), st.floats(0, 8), st.floats(-math.pi, math.pi))
action_st = st.tuples(st.floats(-1.0, 1.0), st.floats(-4.0, 3.0))


def _scene(ego, others):
    x0 = np.array([ego[0], ego[1], ego[2], 0.0, ego[3], 0.0])
    o = np.array([[ego[0] + dx, ego[1] + dy, v, phi] for dx, dy, v, phi in others]).reshape(-1, 4)
    return x0, SHIELD.predict_others(o, np.zeros(len(o)), SC)


@each_solver
@FAST
@given(ego_st, st.lists(other_st, max_size=4), action_st)
def test_output_within_bounds_and_finite(solver, ego, others, action):
    x0, pred = _scene(ego, others)
    r = SHIELDS[solver].solve(x0, np.array(action), pred)
    assert np.all(np.isfinite(r.u))
    assert -P.delta_max - 1e-9 <= r.u[0] <= P.delta_max + 1e-9 and P.a_min - 1e-9 <= r.u[1] <= P.a_max + 1e-9
    assert np.all(r.u_seq[:, 0] <= P.delta_max + 1e-9) and np.all(r.u_seq[:, 1] >= P.a_min - 1e-9)


@each_solver
@FAST
@given(ego_st, action_st)
def test_policy_action_kept_when_already_safe(solver, ego, action):
    x0, pred = _scene(ego, [(0.0, 60.0, 0.0, 0.0)])  # one car far away
    u = np.clip(np.array(action), [-P.delta_max, P.a_min], [P.delta_max, P.a_max])
    shield = SHIELDS[solver]
    r = shield.solve(x0, np.array(action), pred)
    if shield.is_safe(shield.rollout(x0, np.tile(u, (shield.s.steps, 1))), pred, u, shield.last_problem)[0]:
        assert r.status == "pass"
        np.testing.assert_array_equal(r.u, u)


@each_solver
@FAST
@given(ego_st, st.lists(other_st, min_size=1, max_size=3), action_st)
def test_corrections_satisfy_linearized_constraints_and_infeasible_gives_the_stop(solver, ego, others, action):
    x0, pred = _scene(ego, others)
    shield = SHIELDS[solver]
    r = shield.solve(x0, np.array(action), pred)
    if r.status == "corrected":
        if not r.capped:  # the QP's own solution (a capped one is the policy's or QP's with less acceleration)
            a, lo, hi, x = shield.last_qp
            v = a @ x
            assert np.all(v >= lo - 1e-4) and np.all(v <= hi + 1e-4)
        assert shield.is_safe(r.horizon, pred, r.u_seq[-1], shield.last_problem)[0]  # and the nonlinear check
    elif r.status == "fallback":
        assert r.u[1] == P.a_min  # strongest braking, steering held
        assert r.u[0] == pytest.approx(np.clip(action[0], -P.delta_max, P.delta_max))


@each_solver
def test_a_stopped_car_ahead_makes_the_shield_brake(solver):
    # the horizon's QP (the paper's shield: with the stopping condition this gap calls for full braking)
    SHIELD = HORIZON_ONLY[solver]
    x0 = np.array([1.875, -45, 8.0, 0, math.pi / 2, 0])
    # centre gap at which braking at 2.5 m/s^2 over the horizon just keeps the circles distance_m apart
    t = SHIELD.s.steps * 0.1
    gap = 2 * SHIELD.c.circle_offset_m + SHIELD.s.distance_m + 8.0 * t - 0.5 * 2.5 * t * t
    pred = SHIELD.predict_others(np.array([[1.875, -45 + gap, 0.0, math.pi / 2]]), np.zeros(1), SC)
    r = SHIELD.solve(x0, np.array([0.0, 1.5]), pred)
    assert r.status == "corrected" and r.u[1] < -2.0 and r.min_distance_m >= SHIELD.s.distance_m - 1e-6
    pred_close = SHIELD.predict_others(np.array([[1.875, -45 + gap - 3.0, 0.0, math.pi / 2]]), np.zeros(1), SC)
    r = SHIELD.solve(x0, np.array([0.05, 1.5]), pred_close)  # too close to stop in time: emergency braking
    assert r.status == "fallback" and r.u[1] == P.a_min and r.u[0] == pytest.approx(0.05)


def test_the_controlled_stop_steers_as_told_within_the_steering_rate():
    x0 = np.array([1.875, -45, 8.0, 0, math.pi / 2, 0])
    pred = SHIELD.predict_others(np.array([[1.875, -40.0, 0.0, math.pi / 2]]), np.zeros(1), SC)  # too close
    r = SHIELD.solve(x0, np.array([0.05, 1.5]), pred, delta_hold=0.05, delta_stop=-0.02)
    assert r.status == "fallback" and r.u[1] == P.a_min and r.u[0] == pytest.approx(-0.02)
    assert np.all(r.u_seq == r.u)  # the horizon shows the stop it will drive
    r = SHIELD.solve(x0, np.array([0.05, 1.5]), pred, delta_hold=0.05, delta_rate=0.01, delta_stop=-0.02)
    assert r.u[0] == pytest.approx(0.04)  # one step of the rate from the present angle
    r = SHIELD.solve(x0, np.array([0.05, 1.5]), pred, delta_hold=0.05, delta_stop=float("nan"))
    assert r.u[0] == pytest.approx(0.05)  # no usable angle: held


def test_both_solvers_find_the_same_correction():
    # a car standing in the lane ahead: the QP's optimum is unique, DAQP exact, OSQP to its tolerance
    x0 = np.array([1.875, -45, 8.0, 0, math.pi / 2, 0])
    t = SHIELD.s.steps * 0.1
    gap = 2 * SHIELD.c.circle_offset_m + SHIELD.s.distance_m + 8.0 * t - 0.5 * 2.0 * t * t  # 2 m/s^2 is enough
    pred = SHIELD.predict_others(np.array([[1.875, -45 + gap, 0.0, math.pi / 2]]), np.zeros(1), SC)
    exact, admm = (HORIZON_ONLY[s].solve(x0, np.array([0.0, 1.5]), pred) for s in SOLVERS)
    assert exact.status == admm.status == "corrected" and exact.iterations == admm.iterations
    np.testing.assert_allclose(exact.u_seq, admm.u_seq, atol=2e-3)
    assert exact.min_distance_m >= SHIELD.s.distance_m - 1e-6


@pytest.fixture(scope="module")
def tracker():
    ctx = TaskContext(SC, "left")
    torch.manual_seed(0)
    actor, critic = Actor(ctx.layout.dim, (32, 32)), Critic(ctx.layout.dim, (32, 32))
    s = ActionScaling.from_vehicle(P)
    meta = {"action_scale": list(s.scale), "action_offset": list(s.offset)}
    tr = Tracker(ctx, Policy(actor, critic, NumpyMLP(actor.net, "tanh"), NumpyMLP(critic.net, "softplus"), meta))
    tr.set_candidates(pregenerated_paths(SC, "left"))
    return tr


anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(anyfloat, min_size=6, max_size=6),
    st.lists(st.tuples(anyfloat, anyfloat, anyfloat, anyfloat, st.integers(-5, 20)), max_size=6),
    st.dictionaries(st.sampled_from(["ns", "ew", "right", "bogus"]), st.sampled_from(["red", "yellow", "green", "?"])),
)
def test_fuzzed_inputs_never_raise_and_give_finite_bounded_commands(tracker, ego, vehicles, lights):
    v = (
        VehicleArrays(
            *(np.array([row[i] for row in vehicles], dtype=float) for i in range(4)),
            np.array([row[4] for row in vehicles], dtype=int),
        )
        if vehicles
        else VehicleArrays.empty()
    )
    d = tracker.step(np.array(ego), v, lights)
    assert np.all(np.isfinite(d.command))
    assert abs(d.command[0]) <= P.delta_max and P.a_min <= d.command[1] <= P.a_max
    if tracker.envelope_problem(np.array(ego)) is not None:
        assert d.shield_status == "stop" and d.command[1] == P.a_min and "ego" in d.stop_reason


def test_a_car_stopped_close_ahead_does_not_lock_the_shield_in_emergency_braking():
    # queued: ego at standstill with the leader's rear 1 m ahead (circle distance 3.0 - 1.0 = 2.0 m < 3 m)
    x0 = np.array([1.875, -45, 0.0, 0, math.pi / 2, 0])
    pred = SHIELD.predict_others(np.array([[1.875, -39.2, 0.0, math.pi / 2]]), np.zeros(1), SC)
    hold = SHIELD.solve(x0, np.array([0.0, -1.0]), pred)
    assert hold.status == "pass"  # staying put keeps the distance: allowed
    creep = SHIELD.solve(x0, np.array([0.0, 1.5]), pred)
    assert creep.status in ("corrected", "fallback") and creep.u[1] <= 0.0  # closing in is not


def test_nearby_vehicles_keep_crossing_traffic_and_drop_followers():
    from idc_control.situation import nearby_vehicles

    ctx = TaskContext(SC, "left")
    ego = np.array([1.875, -30.0, 6.0, 0.0, math.pi / 2, 0.0])
    r = {code: route.index for code, route in SC.routes.items()}
    # follower on our lane, a crossing car ahead-right, a car far away, an oncoming left-turner, a car
    # passing in the next lane from behind (kept)
    v = VehicleArrays(
        np.array([1.875, 10.0, 1.875, -1.875, 5.625]),
        np.array([-38.0, -20.0, 80.0, -10.0, -36.0]),
        np.array([math.pi / 2, math.pi, math.pi / 2, -math.pi / 2, math.pi / 2]),
        np.array([6.0, 8.0, 8.0, 5.0, 8.0]),
        np.array([r["dl"], r["rl"], r["dl"], r["ur"], r["du"]]),
    )
    others, curv = nearby_vehicles(ctx, ego, v, 30.0)
    assert others.shape == (3, 4)
    np.testing.assert_allclose(others[:, 0], [10.0, -1.875, 5.625])  # follower and far car left out
    assert curv[0] == 0.0 and curv[1] == pytest.approx(1.0 / SC.turn_radius_m("ur"))  # rl straight, ur left


def test_the_shield_brakes_for_a_car_outside_the_interested_groups(tracker):
    # east-west traffic is not among the left task's interested routes, yet it is about to cross ahead
    ego = np.array([1.875, -20.0, 8.0, 0.0, math.pi / 2, 0.0])
    rl = SC.routes["rl"].index
    v = VehicleArrays(np.array([6.0]), np.array([-13.0]), np.array([math.pi]), np.array([8.0]), np.array([rl]))
    tracker.set_candidates(tracker.paths)
    d = tracker.step(ego, v, {"ns": "green", "ew": "green", "right": "green"})
    assert d.shield_status in ("corrected", "fallback") and d.command[1] < 0.0
    blind = Tracker(tracker.ctx, tracker.policy, TrackerSettings(shield=ShieldSettings(all_vehicles=False)))
    blind.set_candidates(tracker.paths)
    raw = blind.step(ego, v, {"ns": "green", "ew": "green", "right": "green"})
    assert raw.shield_status == "pass"  # the networks' slots alone do not see it


@FAST
@given(ego_st, st.lists(other_st, max_size=4), action_st, st.floats(-0.3, 0.3), st.floats(0.01, 0.1))
def test_steering_rate_bound_holds_for_every_step_of_the_sequence(ego, others, action, hold, rate):
    x0, pred = _scene(ego, others)
    r = SHIELD.solve(x0, np.array(action), pred, delta_hold=hold, delta_rate=rate)
    reach = rate * np.arange(1, SHIELD.s.steps + 1)  # step k may be (k + 1) rate steps from the present angle
    assert np.all(np.abs(r.u_seq[:, 0] - hold) <= reach + 1e-6)
    assert abs(r.u[0] - hold) <= rate + 1e-6


@FAST
@given(ego_st, st.lists(st.tuples(st.floats(-0.4, 0.4), st.floats(-3.0, 1.5)), min_size=5, max_size=5))
def test_compiled_rollout_equals_ego_step(ego, controls):
    from idc_control.vehicle import ego_step

    x = np.array([ego[0], ego[1], ego[2], 0.0, ego[3], 0.0])
    u = np.array(controls)
    got = SHIELD.rollout(x, u)
    for k in range(len(u)):
        x = ego_step(x, u[k], P)
        np.testing.assert_allclose(got[k + 1], x, rtol=0, atol=1e-10)


@FAST
@given(ego_st, st.lists(other_st, min_size=1, max_size=4), action_st)
def test_compiled_safety_check_agrees_with_the_constraint_functions(ego, others, action):
    from idc_control.constraints import ConstraintSettings, road_violation, vehicle_distances

    SHIELD = HORIZON_ONLY["daqp"]
    x0, pred = _scene(ego, others)
    u = np.clip(np.array(action), [-P.delta_max, P.a_min], [P.delta_max, P.a_max])
    states = SHIELD.rollout(x0, np.tile(u, (SHIELD.s.steps, 1)))
    safe, dmin = SHIELD.is_safe(states, pred)  # no problem given: distance_m for every pair, road_margin_m
    cs = ConstraintSettings(road_margin_m=SHIELD.s.road_margin_m, eps=1e-300)
    d = np.stack([vehicle_distances(states[k], pred[k], cs) for k in range(1, len(states))])
    road = np.stack([road_violation(states[k], SHIELD.road, cs) for k in range(1, len(states))])
    assert dmin == pytest.approx(float(d.min()), abs=1e-9)
    expected = bool((d >= SHIELD.s.distance_m - 1e-9).all() and (road <= 1e-9).all())
    assert safe == expected


def test_stopping_condition_brakes_early_for_a_standing_queue_only_in_the_own_lane():
    paper = SafetyShield(P, RoadBounds.for_task(SC, "left"), settings=PAPER)
    x0 = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    queue = np.array([[1.875, -40.0, 0.0, math.pi / 2]])  # standing 20 m ahead (centres) in the ego's lane
    for shield, kept in ((paper, True), (SHIELD, False)):
        pred = shield.predict_others(queue, np.zeros(1), SC)
        r = shield.solve(x0, np.array([0.0, 1.5]), pred)
        # 1 s at full throttle keeps 3 m (the paper's shield passes it), but then 9.5 m/s cannot stop in time
        assert (r.status == "pass") == kept, r.status
    assert r.u[1] < 0.0 and r.capped
    next_lane = np.array([[1.875 + 3.75, -40.0, 0.0, math.pi / 2]])  # the same car one lane over: not in the way
    r = SHIELD.solve(x0, np.array([0.0, 1.5]), SHIELD.predict_others(next_lane, np.zeros(1), SC))
    assert r.status == "pass"


def test_stopping_condition_assumes_the_leader_may_brake_hard():
    # a leader 20 m ahead at the ego's 8 m/s: driving on at constant speed it is no threat, but if it brakes at
    # 6 m/s^2 (RSS's leader braking) the ego at full throttle for 1 s more could not stop behind it
    x0 = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    leader = np.array([[1.875, -40.0, 8.0, math.pi / 2]])
    cruising = SafetyShield(
        P, RoadBounds.for_task(SC, "left"), settings=replace(ShieldSettings(), stopping_others_decel_mps2=0.0)
    )
    braking = SafetyShield(
        P, RoadBounds.for_task(SC, "left"), settings=replace(ShieldSettings(), stopping_others_decel_mps2=6.0)
    )
    assert cruising.solve(x0, np.array([0.0, 1.5]), cruising.predict_others(leader, np.zeros(1), SC)).status == "pass"
    r = braking.solve(x0, np.array([0.0, 1.5]), braking.predict_others(leader, np.zeros(1), SC))
    assert r.status == "corrected" and r.u[1] < 1.5


def test_stopping_condition_covers_a_car_crossing_ahead_that_does_not_brake():
    # a car from the right crossing the ego's lane 18 m ahead at 8 m/s: if it brakes it stops short of the lane,
    # if it drives on it is in the lane when the ego, braking only after 1 s more at full throttle, gets there
    x0 = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    crossing = np.array([[15.0, -42.0, 8.0, math.pi]])
    r = SHIELD.solve(
        x0, np.array([0.0, 1.5]), SHIELD.predict_others(crossing, np.zeros(1), SC, SHIELD.prediction_steps)
    )
    assert r.status in ("corrected", "fallback") and r.u[1] < 1.5
    # the same car oncoming in the next lane (it comes towards the ego: the yield rule's and the horizon's)
    oncoming = np.array([[-1.875, -30.0, 8.0, -math.pi / 2]])
    r = SHIELD.solve(
        x0, np.array([0.0, 1.5]), SHIELD.predict_others(oncoming, np.zeros(1), SC, SHIELD.prediction_steps)
    )
    assert r.status == "pass"


def test_stopping_condition_covers_a_red_light_runner_coming_in_from_the_side_at_an_obtuse_angle():
    """A car at 8 m/s heading 110 degrees off the ego's heading (coming from the front-left, as a cross-traffic
    red-light runner meets a turning ego) crosses the ego's lane 18 m ahead: flagged as going on against its
    light, it is checked with stopping_side_traffic and taken for oncoming traffic without it; unflagged (its
    light is green: it keeps its give-way rule), it is oncoming traffic either way."""
    x0 = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    heading = math.pi / 2 - math.radians(110.0)
    t_cross = 2.0
    at = np.array([1.875, -42.0]) - 8.0 * t_cross * np.array([math.cos(heading), math.sin(heading)])
    runner = np.array([[at[0], at[1], 8.0, heading]])
    side = SafetyShield(P, RoadBounds.for_task(SC, "left"), settings=replace(SHIELD.s, stopping_side_traffic=True))
    no_side = SafetyShield(P, RoadBounds.for_task(SC, "left"), settings=replace(SHIELD.s, stopping_side_traffic=False))
    for shield, flagged, checked in ((side, True, True), (no_side, True, False), (side, False, False)):
        r = shield.solve(
            x0,
            np.array([0.0, 1.5]),
            shield.predict_others(runner, np.zeros(1), SC, shield.prediction_steps),
            after_stop=np.array([flagged]),
        )
        assert (r.status != "pass") == checked, (flagged, r.status)


def test_a_standing_ego_stays_out_of_the_path_of_a_car_that_goes_on_against_its_red_light():
    """The ego at 6 m/s asking for 1 m/s^2 would, braking after the horizon, stand on a crossing lane's
    centreline (y = -13, its centre at y = -13.1); a car 47 m up that lane at 8 m/s gets there after the ego
    stands. Unflagged, the condition ends when the ego stands (the car would drive into a standing
    ego); flagged by ``after_stop`` (a red-light runner), the ego must not stand there: the shield brakes
    earlier."""
    x0 = np.array([1.875, -30.0, 6.0, 0.0, math.pi / 2, 0.0])
    runner = np.array([[-45.0, -13.0, 8.0, 0.0]])  # heading east along y = -13, crossing the ego's lane
    pred = SHIELD.predict_others(runner, np.zeros(1), SC, SHIELD.prediction_steps)
    u = np.array([0.0, 1.0])
    free = SHIELD.solve(x0, u, pred)
    flagged = SHIELD.solve(x0, u, pred, after_stop=np.array([True]))
    assert free.status == "pass"
    assert flagged.status != "pass" and flagged.u[1] < u[1]
    with pytest.raises(ValueError, match="after_stop"):
        SHIELD.solve(x0, u, pred, after_stop=np.array([True, False]))


def test_stopping_condition_covers_a_car_alongside_that_merges_into_the_ego_lane():
    """A car 4 m ahead (centres) in the next lane at 1 m/s, turned 16 degrees into the ego's lane; the ego at
    5 m/s asks for full throttle. After the horizon the ego is beside the car, its centre ahead of the car's:
    taken for a follower, the car was not checked, and the ego that stops there has the car in its side. Beside
    the ego (up to ``ALONGSIDE_M`` behind its centre) it is checked: the shield brakes behind it."""
    x0 = np.array([1.875, -60.0, 5.0, 0.0, math.pi / 2, 0.0])
    car = np.array([[5.625, -56.0, 1.0, math.pi / 2 + math.radians(16.0)]])
    pred = SHIELD.predict_others(car, np.zeros(1), SC, SHIELD.prediction_steps)
    r = SHIELD.solve(x0, np.array([0.0, 1.5]), pred)
    assert r.status != "pass" and r.u[1] < 0.0, r
    # the same car driving straight on in its own lane is no threat
    along = np.array([[5.625, -56.0, 1.0, math.pi / 2]])
    r = SHIELD.solve(x0, np.array([0.0, 1.5]), SHIELD.predict_others(along, np.zeros(1), SC, SHIELD.prediction_steps))
    assert r.status == "pass", r


def test_stopping_condition_checks_the_stop_along_the_path_not_a_swerve():
    # with the wheels turned hard left, braking from 9 m/s would curve away from the car standing ahead; the
    # controlled stop follows the lane (delta_stop 0), and that stop must be possible: the shield brakes
    x0 = np.array([1.875, -62.0, 9.0, 0.0, math.pi / 2, 0.0])
    queue = np.array([[1.875, -44.0, 0.0, math.pi / 2]])
    pred = SHIELD.predict_others(queue, np.zeros(1), SC)
    swerving = SHIELD.solve(x0, np.array([0.3, 1.5]), pred)  # no stop angle given: the swerve's angle is held
    r = SHIELD.solve(x0, np.array([0.3, 1.5]), pred, delta_stop=0.0)
    assert r.status in ("corrected", "fallback") and r.u[1] < swerving.u[1] and r.u[1] < 0.0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    v0=st.floats(0.0, 9.0),
    lead_v=st.floats(0.0, 9.0),
    lead_decel=st.floats(0.0, 6.0),
    gap=st.floats(6.0, 60.0),
    throttle=st.floats(-0.2, 0.4),
)
def test_the_shield_keeps_a_way_to_stop_behind_a_braking_leader(v0, lead_v, lead_decel, gap, throttle):
    """The guarantee: from a state where the ego can stop behind its leader, whatever the policy asks (here a
    throttle and a steering pull), the shield's commands never bring it within the collision distance of a
    leader that brakes no harder than the condition assumes, down to a standstill."""
    from idc_control.constraints import ConstraintSettings, vehicle_distances
    from idc_control.vehicle import ego_step

    x = np.array([1.875, -70.0, v0, 0.0, math.pi / 2, 0.0])
    lead = np.array([1.875, -70.0 + gap, lead_v, math.pi / 2])
    brake = np.tile([0.0, P.a_min], (SHIELD.s.steps, 1))
    pred = SHIELD.predict_others(lead[None], np.zeros(1), SC)
    assume(SHIELD._check(x, brake, pred, SHIELD.problem(x, pred[0]))[2])  # the ego can stop behind it now
    closest = math.inf
    for _ in range(120):
        pred = SHIELD.predict_others(lead[None], np.zeros(1), SC)
        r = SHIELD.solve(x, np.array([throttle * 0.1, P.a_max]), pred, delta_hold=0.0)
        x = np.asarray(ego_step(x, r.u, P), float)
        lead[2] = max(lead[2] - lead_decel * 0.1, 0.0)
        lead[1] += lead[2] * 0.1
        closest = min(closest, float(vehicle_distances(x, lead[None], ConstraintSettings()).min()))
    assert closest >= ConstraintSettings().collision_distance_m, closest


def test_a_car_closing_in_within_one_step_gives_the_stop_without_a_qp():
    # position and heading one step ahead do not depend on the command: a car that will be too close by then
    # makes every command unsafe, and the shield stops without solving a QP that cannot be feasible
    x0 = np.array([1.875, -40.0, 0.0, 0.0, math.pi / 2, 0.0])
    oncoming = np.array([[1.875, -34.2, 8.0, -math.pi / 2]])  # circle centres 3.0 m apart now, 2.2 m in 0.1 s
    pred = SHIELD.predict_others(oncoming, np.zeros(1), SC)
    r = SHIELD.solve(x0, np.array([0.1, 1.0]), pred, delta_hold=0.05)
    assert (r.status, r.iterations) == ("fallback", 0)
    np.testing.assert_allclose(r.u, [0.05, P.a_min])


def test_stopping_condition_brakes_early_for_a_car_standing_across_the_path():
    x0 = np.array([1.875, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    across = np.array([[1.875, -40.0, 0.0, 0.0]])  # standing across the ego's lane 20 m ahead (not a leader)
    leaders_only = SafetyShield(
        P, RoadBounds.for_task(SC, "left"), settings=replace(ShieldSettings(), stopping_tail_standing_mps=0.0)
    )
    for shield, kept in ((leaders_only, True), (SHIELD, False)):
        r = shield.solve(x0, np.array([0.0, 1.5]), shield.predict_others(across, np.zeros(1), SC))
        assert (r.status == "pass") == kept, r.status
    assert r.u[1] < 0.0
    moving = np.array([[1.875, -40.0, 8.0, 0.0]])  # the same car crossing at speed: no standing obstacle
    r = SHIELD.solve(x0, np.array([0.0, 1.5]), SHIELD.predict_others(moving, np.zeros(1), SC))
    assert r.status == "pass"


def test_a_car_standing_in_the_road_margin_may_drive_on_along_its_lane():
    # a circle centre 0.2 m into the margin (the outer exit lane of the right turn): no command moves it out
    # within a step, so the shield demands "no further out than now" instead of stopping for ever
    shield = SafetyShield(P, RoadBounds.for_task(SC, "right"))
    x0 = np.array([30.0, -10.45, 0.0, 0.0, 0.0, 0.0])  # east arm, road edge at y = -11.25, margin 1.0
    r = shield.solve(x0, np.array([0.0, 1.0]), shield.predict_others(np.zeros((0, 4)), np.zeros(0), SC))
    assert r.status in ("pass", "corrected"), r.status
    assert r.u[1] > 0.0
    moving = x0 + np.array([0.0, 0.0, 6.0, 0.0, 0.0, 0.0])  # the same at 6 m/s, steering right: further out
    drifting = shield.solve(moving, np.array([-0.2, 0.0]), shield.predict_others(np.zeros((0, 4)), np.zeros(0), SC))
    assert drifting.status == "corrected" and drifting.u[0] > -0.2
    assert drifting.horizon[1:, 1].min() >= -10.45 - 0.02  # held at the margin it stood in (to linearization)


@pytest.mark.parametrize("stop_steering", ["path", "hold"])
def test_the_tracker_s_controlled_stop_follows_the_chosen_path(tracker, stop_steering):
    # 1 m right of the chosen path at 8 m/s, a car standing 6 m ahead: the stop steers back onto the path
    # (a held angle, braking for seconds, drives a circle into the next lane)
    from idc_control.lateral_governor import pursuit_steering
    from idc_control.tracker import STOP_LOOKAHEAD_S

    tr = Tracker(tracker.ctx, tracker.policy, TrackerSettings(stop_steering=stop_steering))
    tr.set_candidates(tracker.paths[:1])
    path = tr.paths[0]
    i = int(np.searchsorted(path.s, 25.0))
    n = np.array([-math.sin(path.heading[i]), math.cos(path.heading[i])])
    xy = path.xy[i] - 1.0 * n
    ahead = xy + 6.0 * np.array([math.cos(path.heading[i]), math.sin(path.heading[i])])
    ego = np.array([xy[0], xy[1], 8.0, 0.0, path.heading[i], 0.0])
    v = VehicleArrays(
        np.array([ahead[0]]),
        np.array([ahead[1]]),
        np.array([path.heading[i]]),
        np.array([0.0]),
        np.array([SC.routes["dl"].index]),
    )
    tr.last_command = np.array([-0.03, 0.0])
    d = tr.step(ego, v, {"ns": "green", "ew": "red", "right": "green"})
    assert d.shield_status == "fallback" and d.command[1] == P.a_min
    if stop_steering == "hold":
        assert d.command[0] == pytest.approx(-0.03)
    else:
        want = pursuit_steering(8.0, float(path.curvature[i]), -1.0, 0.0, P.wheelbase, STOP_LOOKAHEAD_S)
        assert want > 0.0 and d.command[0] == pytest.approx(want, rel=1e-3, abs=1e-4)


def test_reset_starts_a_new_drive_as_a_fresh_tracker_would(tracker):
    """Evaluation runs a worker's episodes through one tracker: its controlled stop held the steering angle with
    which the episode before ended (so one episode timed out, passed or left the road depending on
    which episode the worker had run before it). reset() forgets it; new candidates alone do not (on the car they
    arrive while it drives)."""
    tr = Tracker(tracker.ctx, tracker.policy, TrackerSettings(stop_steering="hold"))
    tr.set_candidates(tracker.paths[:1])
    path = tr.paths[0]
    i = int(np.searchsorted(path.s, 25.0))
    ahead = path.xy[i] + 6.0 * np.array([math.cos(path.heading[i]), math.sin(path.heading[i])])
    ego = np.array([path.xy[i][0], path.xy[i][1], 8.0, 0.0, path.heading[i], 0.0])
    v = VehicleArrays(
        np.array([ahead[0]]),
        np.array([ahead[1]]),
        np.array([path.heading[i]]),
        np.array([0.0]),
        np.array([SC.routes["dl"].index]),
    )
    lights = {"ns": "green", "ew": "red", "right": "green"}
    fresh = Tracker(tracker.ctx, tracker.policy, TrackerSettings(stop_steering="hold"))
    fresh.set_candidates(tracker.paths[:1])
    want = fresh.step(ego, v, lights)
    assert want.shield_status == "fallback" and want.command[0] == 0.0
    tr.last_command = np.array([0.3, 1.0])  # how the episode before ended
    tr.set_candidates(tracker.paths[:1])
    assert tr.step(ego, v, lights).command[0] == pytest.approx(0.3)
    tr.last_command = np.array([0.3, 1.0])
    tr.reset()
    tr.set_candidates(tracker.paths[:1])
    got = tr.step(ego, v, lights)
    np.testing.assert_array_equal(got.command, want.command)
    assert (got.chosen, got.shield_status) == (want.chosen, want.shield_status)


def test_the_path_keeping_stop_follows_the_ego_s_own_lane_and_keeps_it_while_the_stop_lasts(tracker):
    # in the box of the left turn, 0.3 m right of the inner lane's path, a car standing 6 m ahead, the critic's
    # choice forced onto the outer lane's path (4.7 m further right): the stop steers back onto the inner path,
    # the one the ego is on, and keeps aiming there on the next cycle although the ego now stands nearer the
    # outer path (a stop that changes its target mid-way swings the wheels across the lanes)
    paths = tracker.paths
    inner, outer = 0, len(paths) - 1
    path = paths[inner]
    i = int(np.searchsorted(path.s, 70.0))
    heading, n = path.heading[i], np.array([-math.sin(path.heading[i]), math.cos(path.heading[i])])

    def scene(right_m):
        xy = path.xy[i] - right_m * n
        ahead = xy + 6.0 * np.array([math.cos(heading), math.sin(heading)])
        return (
            np.array([xy[0], xy[1], 8.0, 0.0, heading, 0.0]),
            VehicleArrays(
                np.array([ahead[0]]),
                np.array([ahead[1]]),
                np.array([heading]),
                np.array([0.0]),
                np.array([SC.routes["dl"].index]),
            ),
        )

    lights = {"ns": "green", "ew": "red", "right": "green"}

    def stop_angle(candidates, right_m, chosen):
        tr = Tracker(tracker.ctx, tracker.policy, TrackerSettings(stop_steering="path", hysteresis=1e9))
        tr.set_candidates(candidates)
        tr.chosen = chosen
        d = tr.step(*scene(right_m), lights)
        assert d.shield_status == "fallback"
        return tr, d.command[0]

    _, on_inner = stop_angle([paths[inner]], 0.3, 0)
    _, on_outer = stop_angle([paths[outer]], 0.3, 0)
    assert on_inner > on_outer + 0.05  # the two lanes' arcs differ: the inner one lies to the left
    tr, first = stop_angle(paths, 0.3, outer)
    assert tr.chosen == outer and tr.stop_path == inner and first == pytest.approx(on_inner)
    second = tr.step(*scene(3.0), lights)  # now 1.7 m from the outer path, 3 m from the inner one
    assert second.shield_status == "fallback" and tr.stop_path == inner
    _, fresh = stop_angle(paths, 3.0, outer)  # a stop that began here would follow the outer path
    assert second.command[0] > fresh + 0.05


def test_stopping_condition_assumes_a_car_turning_into_the_ego_s_lane_may_brake_there():
    # going straight north through the junction at 5.5 m/s; a right-turner from the east at 8 m/s turns into the
    # ego's exit lane 10 m ahead. Driving on it stays ahead, and braking on its present heading it stops beside
    # the lane: only braking once it is in the lane (along its predicted path) calls for braking now
    x0 = np.array([8.26, 5.52, 5.54, 0.0, math.radians(84.6), 0.0])
    turning = np.array([[18.08, 10.88, 7.9, math.radians(159.0)]])
    results = {}
    for merging_brake in (False, True):
        shield = SafetyShield(
            P,
            RoadBounds.for_task(SC, "straight"),
            settings=replace(ShieldSettings(), stopping_merging_brake=merging_brake),
        )
        pred = shield.predict_others(turning, np.full(1, -0.12), SC, shield.prediction_steps)
        results[merging_brake] = shield.solve(x0, np.array([0.0, 1.5]), pred)
    assert results[False].status == "pass"
    assert results[True].status == "corrected" and results[True].u[1] < 0.0


def test_stopping_condition_checks_the_stop_the_fallback_drives_along_the_path():
    # the policy swerves left (0.25 rad for the whole horizon) towards a car standing 20 m ahead on the path.
    # Held at that angle, the checked stop curves away from the car; the tracker's controlled stop steers back
    # onto the path, into the car: given the path, the condition checks that stop and brakes now
    shield = SafetyShield(P, RoadBounds.for_task(SC, "straight"))
    y = np.linspace(-80.0, 0.0, 161)
    path = shield.stop_path(
        np.stack([np.full_like(y, 5.625), y], -1), np.full(len(y), math.pi / 2), np.zeros(len(y)), 1.0
    )
    x0 = np.array([5.625, -60.0, 7.0, 0.0, math.pi / 2, 0.0])
    pred = shield.predict_others(np.array([[5.625, -40.0, 0.0, math.pi / 2]]), np.zeros(1), SC, shield.prediction_steps)
    held = shield.solve(x0, np.array([0.25, 1.5]), pred, delta_stop=0.25)
    along = shield.solve(x0, np.array([0.25, 1.5]), pred, delta_stop=0.25, stop_path=path)
    assert held.u[1] > 1.0
    assert along.u[1] < 0.0


def test_a_control_cycle_compiles_nothing_after_start_up(tracker):
    # the compiled stopping condition is specialised at start-up (shield_kernels.warm_up); a path handed over in
    # another array type (read-only, as Path's are) would compile a second version inside a cycle (tens of s)
    from idc_control import shield_kernels

    tracker.set_candidates(pregenerated_paths(SC, "left"))
    p = tracker.paths[0]
    j = int(np.searchsorted(p.s, p.s[5] + 25.0))
    ego = np.array([p.xy[5, 0], p.xy[5, 1], 6.0, 0.0, p.heading[5], 0.0])
    ahead = VehicleArrays(
        np.array([p.xy[j, 0]]), np.array([p.xy[j, 1]]), np.array([p.heading[j]]), np.array([0.0]), np.array([0])
    )
    tracker.step(ego, ahead, {})  # a standing car 25 m ahead: the stopping condition is checked
    assert len(shield_kernels.stopping_tail_safe.signatures) == 1
