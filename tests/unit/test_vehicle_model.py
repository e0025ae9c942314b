"""F_ego (eq. 3): hand-computed values, numpy/torch agreement, stability at standstill; F_pred (Table II)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from idc_control.prediction import predict_step
from idc_control.vehicle import ActionScaling, VehicleParams, ego_step
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

P = VehicleParams()


def test_straight_acceleration_by_hand():
    x = np.array([1.0, 2.0, 5.0, 0.0, 0.0, 0.0])
    nxt = ego_step(x, np.array([0.0, 1.0]), P)
    np.testing.assert_allclose(nxt, [1.5, 2.0, 5.1, 0.0, 0.0, 0.0], atol=1e-12)


def test_steering_step_by_hand():
    # v = 10 m/s, delta = 0.05 rad from straight driving north: numbers worked out from eq. (3) by hand.
    m, iz, k, lf, lr, dt = 1520.0, 2640.0, -155495.0, 1.19, 1.46, 0.1
    v, delta = 10.0, 0.05
    vy_hand = (dt * (-k * delta * v)) / (m * v - dt * 2 * k)  # = 7774.75 / (15200 + 31099)
    w_hand = (-dt * (-lf * k * delta * v)) / (dt * (lf**2 + lr**2) * k - iz * v)
    assert vy_hand == pytest.approx(0.167925, rel=1e-5)
    assert w_hand == pytest.approx(0.113431, rel=1e-4)
    x = np.array([0.0, 0.0, v, 0.0, math.pi / 2, 0.0])
    nxt = ego_step(x, np.array([delta, 0.0]), P)
    np.testing.assert_allclose(nxt, [0.0, 1.0, 10.0, vy_hand, math.pi / 2, w_hand], atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=2, max_size=2),
    st.floats(0.0, 15.0),
    st.floats(-2, 2),
    st.floats(-math.pi, math.pi),
    st.floats(-1, 1),
    st.floats(-0.4, 0.4),
    st.floats(-3, 1.5),
)
def test_numpy_and_torch_agree(pos, v, vy, phi, w, delta, a):
    x = np.array([pos[0], pos[1], v, vy, phi, w])
    u = np.array([delta, a])
    ref = ego_step(x, u, P)
    got = ego_step(torch.tensor(x, dtype=torch.float64), torch.tensor(u, dtype=torch.float64), P).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_torch_batch_is_differentiable():
    x = torch.tensor([[0.0, 0.0, 5.0, 0.0, 0.0, 0.0]] * 4, requires_grad=True)
    u = torch.tensor([[0.1, 0.5]] * 4, requires_grad=True)
    ego_step(x, u, P)[:, 3].sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad[:, 0].abs().min() > 0


@pytest.mark.parametrize("delta", [0.0, 0.2, -0.4])
def test_stable_at_standstill(delta):
    x = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.2])  # some lateral motion left over, no speed
    for _ in range(600):
        x = ego_step(x, np.array([delta, 0.0]), P)
        assert np.isfinite(x).all()
    # without speed the implicit tyre terms damp lateral velocity and yaw rate at once; the first step's
    # v_lat * omega coupling leaves a creep of 0.1 * 0.3 * 0.2 = 0.006 m/s, at which the yaw rate is the
    # kinematic v tan(delta) / L and nothing oscillates
    kinematic = x[2] * math.tan(abs(delta)) / P.wheelbase
    assert abs(x[5]) <= 1.2 * kinematic + 1e-12 and abs(x[3]) < 0.01
    assert x[2] == pytest.approx(0.006, abs=1e-3) and np.hypot(x[0], x[1]) < 5.0


def test_creeping_with_full_lock_stays_bounded():
    x = np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    for _ in range(600):
        x = ego_step(x, np.array([0.4, 0.0]), P)
    assert np.isfinite(x).all() and abs(x[5]) < 0.1 and abs(x[3]) < 0.1


def test_action_scaling_matches_authors():
    s = ActionScaling.from_vehicle(P)
    np.testing.assert_allclose(s.to_physical(np.array([1.0, 1.0])), [0.4, 1.5])
    np.testing.assert_allclose(s.to_physical(np.array([-1.0, -1.0])), [-0.4, -3.0])
    np.testing.assert_allclose(s.to_normalized(s.to_physical(np.array([0.3, -0.2]))), [0.3, -0.2])


def test_prediction_turn_rates_reproduce_table_ii():
    sc = load_scenario(resolve_config("crossroad"))
    curv = np.array([1 / sc.turn_radius_m("dl"), -1 / sc.turn_radius_m("dr"), 0.0])
    others = np.array([[0.0, 0.0, 5.0, 0.3], [0.0, 0.0, 4.0, 0.0], [0.0, 0.0, 6.0, 1.0]])
    nxt = predict_step(others, curv, sc, dt=0.1)
    np.testing.assert_allclose(nxt[:, 3] - others[:, 3], [0.1 * 5 / 26.875, -0.1 * 4 / 15.625, 0.0])
    np.testing.assert_allclose(nxt[:, 2], others[:, 2])
    np.testing.assert_allclose(nxt[0, :2], [0.5 * math.cos(0.3), 0.5 * math.sin(0.3)])
    outside = others.copy()
    outside[:, 1] = -60.0
    assert np.allclose(predict_step(outside, curv, sc)[:, 3], outside[:, 3])  # no turning before the junction


def test_own_route_braking_slows_only_the_egos_own_route_and_never_reverses():
    from idc_control.model import SystemModel
    from idc_control.situation import Situation, TaskContext
    from idc_planning.path import stack_paths
    from idc_planning.planner import pregenerated_paths

    sc = load_scenario(resolve_config("crossroad"))
    ctx = TaskContext(sc, "left")
    own = np.zeros(ctx.layout.n_slots, bool)
    own[ctx.own_route_slots] = True
    assert [r for r, m in zip(ctx.slots.route, own) if m] == ["dl", "dl"]  # the left turner's own route
    arrays = stack_paths(pregenerated_paths(sc, "left"))
    others = np.zeros((2, ctx.layout.n_slots, 4))
    others[..., 2] = [[5.0] * ctx.layout.n_slots, [0.1] * ctx.layout.n_slots]
    ego = np.zeros((2, 6))
    ego[:, :2], ego[:, 2] = arrays.xy[0, 150], 5.0
    sit = Situation(ego, others, np.tile(ctx.slots.curvature, (2, 1)), np.zeros(2, int), np.full(2, 150))
    plain = SystemModel(ctx, arrays).step(sit, np.zeros((2, 2))).others
    braked = SystemModel(ctx, arrays, own_route_decel_mps2=2.5).step(sit, np.zeros((2, 2))).others
    np.testing.assert_allclose(braked[..., ~own, :], plain[..., ~own, :])  # other routes: F_pred unchanged
    np.testing.assert_allclose(braked[..., own, :2], plain[..., own, :2])  # this step's move is F_pred's
    np.testing.assert_allclose(braked[0, own, 2], 5.0 - 0.25)
    np.testing.assert_allclose(braked[1, own, 2], 0.0)  # stops, does not reverse
    tarrays = arrays.to(lambda a: torch.as_tensor(a, dtype=torch.float64 if a.dtype.kind == "f" else torch.long))
    tsit = Situation(*(torch.as_tensor(a) for a in (sit.ego, sit.others, sit.curvature, sit.path_index, sit.segment)))
    tb = SystemModel(ctx, tarrays, own_route_decel_mps2=2.5).step(tsit, torch.zeros(2, 2, dtype=torch.float64))
    np.testing.assert_allclose(tb.others.numpy(), braked, atol=1e-12)


def test_brakes_stop_the_car_instead_of_reversing():
    x = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    assert ego_step(x, np.array([0.0, -3.0]), P)[2] == 0.0
    assert ego_step(x, np.array([0.0, -3.0]), P, reverse=True)[2] == pytest.approx(-0.2)
    t = ego_step(torch.tensor(x), torch.tensor([0.0, -3.0]), P)
    assert float(t[2]) == 0.0


def test_compiled_prediction_equals_f_pred():
    """The shield's compiled F_pred (prediction.predict_others) rolls slots as predict_horizon does."""
    from idc_control.prediction import predict_horizon, predict_others

    sc = load_scenario(resolve_config("crossroad"))
    rng = np.random.default_rng(0)
    others = np.c_[rng.uniform(-40, 40, (20, 2)), rng.uniform(0, 8, 20), rng.uniform(-3, 3, 20)]
    curv = rng.choice([0.0, 1 / 26.875, -1 / 15.625], 20)
    jx, jy = sc.spec.junction.x_range_m, sc.spec.junction.y_range_m
    out = np.empty((31, 20, 4))
    predict_others(others, curv, jx[0], jx[1], jy[0], jy[1], 0.1, out)
    np.testing.assert_allclose(out, predict_horizon(others, curv, sc, 30, 0.1), atol=1e-12)
