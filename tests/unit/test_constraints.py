"""Constraint values for constructed cases: touching circles, a car on the road edge, finite gradients."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from idc_control.constraints import ConstraintSettings, RoadBounds, penalty, road_violation, vehicle_distances
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

S = ConstraintSettings(eps=1e-12)


@pytest.fixture(scope="module")
def road():
    return RoadBounds.for_task(load_scenario(resolve_config("crossroad")), "left")


def test_vehicle_in_line_distances():
    ego = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # heading east, circles at x = +-1.4
    other = np.array([[10.0, 0.0, 0.0, 0.0]])  # circles at x = 8.6, 11.4
    d = vehicle_distances(ego, other, S)
    np.testing.assert_allclose(sorted(d[0]), [7.2, 10.0, 10.0, 12.8], atol=1e-6)


def test_touching_circles_have_zero_penalty_and_closer_is_squared(road):
    ego = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.0])  # inside the junction: no road term
    # side by side, circles exactly at the safe distance: no violation
    touching = np.array([[3.5, 0.0, 0.0, math.pi / 2]])
    veh, rd = penalty(ego, touching, road, S)
    assert veh == pytest.approx(0.0, abs=1e-9) and rd == 0.0
    closer = np.array([[3.0, 0.0, 0.0, math.pi / 2]])  # two pairs at 3.0, two at sqrt(9 + 2.8^2)
    veh, _ = penalty(ego, closer, road, S)
    assert veh == pytest.approx(2 * 0.5**2, rel=1e-6)


def test_car_on_the_road_edge(road):
    # The left-turn entry lane spans x in [0, 3.75]; a car 30 m before the stop line with its centre on
    # x = 0.5 has both circle centres 0.5 m from the median, 0.5 m inside the 1.0 m margin.
    ego = np.array([0.5, -55.0, 5.0, 0.0, math.pi / 2, 0.0])
    np.testing.assert_allclose(road_violation(ego, road, S), [0.5, 0.5])
    _, rd = penalty(ego, np.zeros((0, 4)), road, S)
    assert rd == pytest.approx(0.5)
    centred = ego.copy()
    centred[0] = 1.875
    assert penalty(centred, np.zeros((0, 4)), road, S)[1] == 0.0
    # on the approach the ego keeps to its entry lane (x in [0, 3.75]): in the straight lane beside it,
    # its circle centres are 5.625 - (3.75 - 1.0) = 2.875 m past the allowed band
    beside = ego.copy()
    beside[0] = 5.625
    np.testing.assert_allclose(road_violation(beside, road, S), [2.875, 2.875])
    # on the west exit (outbound lanes y in [0, 11.25]); 1.2 m beyond the kerb-side edge
    exit_ = np.array([-60.0, 11.25 - 1.0 + 1.2, 5.0, 0.0, math.pi, 0.0])
    np.testing.assert_allclose(road_violation(exit_, road, S), [1.2, 1.2])


def test_gradient_finite_at_zero_distance(road):
    ego = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.3, 0.0]], requires_grad=True)
    same = torch.tensor([[[0.0, 0.0, 0.0, 0.3]]])
    veh, _ = penalty(ego, same, road, ConstraintSettings())
    veh.sum().backward()
    assert torch.isfinite(ego.grad).all()


def test_speeding_is_penalized_with_the_road_and_only_above_the_limit(road):
    far = np.array([[0.0, 80.0, 0.0, 0.0]])
    s = ConstraintSettings(speed_limit_mps=9.0)
    at_limit = np.array([1.875, -40.0, 9.0, 0.0, math.pi / 2, 0.0])  # centred in its lane
    over = at_limit.copy()
    over[2] = 11.0
    assert penalty(at_limit, far, road, s)[1] == pytest.approx(0.0)
    assert penalty(over, far, road, s)[1] == pytest.approx(4.0)  # (11 - 9)^2
    assert penalty(over, far, road, s)[0] == pytest.approx(0.0)  # not a vehicle violation


_state = st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-math.pi, math.pi))


@settings(max_examples=200, deadline=None)
@given(_state, st.lists(_state, min_size=1, max_size=5), st.sampled_from(["left", "straight", "right"]))
def test_compiled_twins_equal_the_constraint_functions(ego, others, task):
    """constraints.pair_distances (numba, the shield's) equals vehicle_distances; road_excess is the largest
    violation of one circle on one arm where road_violation sums a circle's arms (both arms apply in the
    corner between them): zero together, and the largest arm at least half the sum."""
    from idc_control.constraints import pair_distances, road_excess

    sc = load_scenario(resolve_config("crossroad"))
    road = RoadBounds.for_task(sc, task)
    s = ConstraintSettings(eps=0.0)
    x = np.array([ego[0], ego[1], 5.0, 0.0, ego[2], 0.0])
    o = np.array([[a, b, 3.0, c] for a, b, c in others])
    got = np.empty((len(o), 2, 2))
    pair_distances(x, o, s.circle_offset_m, got)
    np.testing.assert_allclose(got.reshape(len(o), 4), vehicle_distances(x, o, s), atol=1e-9)
    arms = road.arms()
    dirs, stops = np.array([a[0] for a in arms], float), np.array([a[1] for a in arms], float)
    ranges, signs = np.array([a[2] for a in arms], float), np.array([a[3] for a in arms], float)
    excess = road_excess(x, s.circle_offset_m, dirs, stops, ranges, signs, s.road_margin_m)
    summed = float(road_violation(x, road, s).max())
    assert (excess > 1e-9) == (summed > 1e-9)
    assert 0.5 * summed - 1e-9 <= excess <= summed + 1e-9
