"""Lateral acceleration governor: its speed ceiling keeps every curve limit, it only ever lowers the actor's
acceleration, bounds the steering by v^2 tan(delta) / L but never below the path's need, and the tracker applies
it to the chosen path before the shield (and not for the networks alone)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from idc_control.checkpoint import Policy
from idc_control.lateral_governor import (
    GovernorSettings,
    governed_acceleration,
    governed_steering,
    path_steering_need,
    pursuit_steering,
    speed_ceiling,
)
from idc_control.networks import Actor, Critic, NumpyMLP
from idc_control.situation import TaskContext, VehicleArrays
from idc_control.tracker import Tracker, TrackerSettings
from idc_control.vehicle import ActionScaling, VehicleParams
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))
LEFT = pregenerated_paths(SC, "left")[0]
ON = GovernorSettings(lateral_accel_mps2=2.0, decel_mps2=2.0, preview_s=1.0, tasks=("left", "straight", "right"))
OFF = GovernorSettings(lateral_accel_mps2=0.0)
GREEN = {"ns": "green", "ew": "red", "right": "green"}


def test_the_ceiling_keeps_every_curve_limit_and_is_reached_braking_gently():
    v = speed_ceiling(LEFT, ON)
    limit = np.sqrt(ON.lateral_accel_mps2 / np.maximum(np.abs(LEFT.curvature), 1e-9))
    assert np.all(v <= limit + 1e-9)
    assert np.all(-np.diff(v**2) <= 2.0 * ON.decel_mps2 * np.diff(LEFT.s) + 1e-6)
    kappa = np.abs(LEFT.curvature).max()
    assert 0.02 < kappa < 0.1  # the left turn's Bezier (radius ~20 m)
    assert v.min() == pytest.approx(math.sqrt(ON.lateral_accel_mps2 / kappa), rel=1e-3)
    assert v[0] > 12.0  # 40 m of lead-in before the curve: no limit at the start


@settings(max_examples=300, deadline=None)
@given(st.floats(-3.0, 1.5), st.floats(0.0, 15.0), st.floats(0.0, 120.0))
def test_the_governor_only_lowers_the_command_and_never_brakes_harder_than_its_deceleration(accel, speed, s):
    ceiling = speed_ceiling(LEFT, ON)
    a = governed_acceleration(accel, speed, s, LEFT.s, ceiling, ON)
    assert a <= accel
    assert a >= min(accel, -ON.decel_mps2)
    if speed + ON.preview_s * 2.0 <= ceiling.min():  # far below every limit: untouched
        assert a == accel


WHEELBASE = VehicleParams().wheelbase


@settings(max_examples=300, deadline=None)
@given(st.floats(-0.4, 0.4), st.floats(0.0, 15.0), st.floats(-0.1, 0.1), st.floats(-2.0, 2.0), st.floats(-0.3, 0.3))
def test_the_steering_bound_keeps_the_lateral_acceleration_or_the_path_s_need(delta, speed, kappa, dp, dphi):
    need = path_steering_need(speed, kappa, dp, dphi, WHEELBASE, ON)
    d = governed_steering(delta, speed, need, WHEELBASE, ON)
    assert abs(d) <= abs(delta) and d * delta >= 0.0  # only ever towards straight wheels
    if abs(delta) <= need:
        assert d == delta  # following and returning to the path is always allowed
    elif d != delta:  # clipped: to the lateral-acceleration bound, or to the need where that is looser
        assert speed**2 * math.tan(abs(d)) / WHEELBASE == pytest.approx(ON.lateral_accel_mps2, rel=1e-6) or abs(
            d
        ) == pytest.approx(need)


def test_the_pursuit_arc_follows_the_curvature_on_the_path_and_steers_back_onto_it():
    assert pursuit_steering(8.0, 0.05, 0.0, 0.0, WHEELBASE, 1.0) == pytest.approx(math.atan(WHEELBASE * 0.05))
    # 1 m right of a straight path at 8 m/s: back to it 8 m ahead on an arc of curvature 2 * 1 / 8^2
    assert pursuit_steering(8.0, 0.0, -1.0, 0.0, WHEELBASE, 1.0) == pytest.approx(math.atan(WHEELBASE / 32.0))
    assert pursuit_steering(8.0, 0.0, 1.0, 0.0, WHEELBASE, 1.0) < 0.0  # left of it: steer right
    assert pursuit_steering(8.0, 0.0, 0.0, 0.1, WHEELBASE, 1.0) < 0.0  # pointing left of it: steer right
    # heading back already at the rate that meets the path at the target point: nothing more
    assert pursuit_steering(8.0, 0.0, -1.0, math.asin(1.0 / 8.0), WHEELBASE, 1.0) == pytest.approx(0.0, abs=1e-12)
    # at walking pace the arc aims no closer than MIN_LOOKAHEAD_M
    assert pursuit_steering(0.5, 0.0, -1.0, 0.0, WHEELBASE, 1.0) == pytest.approx(math.atan(WHEELBASE * 2.0 / 9.0))


def _flat_out_tracker(governor: GovernorSettings, delta_bias: float = 0.0) -> Tracker:
    """A tracker whose actor always asks for nearly full acceleration (steering tanh(delta_bias) of the full
    angle), on one left path."""
    ctx = TaskContext(SC, "left")
    torch.manual_seed(0)
    actor, critic = Actor(ctx.layout.dim, (16, 16)), Critic(ctx.layout.dim, (16, 16))
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.copy_(torch.tensor([delta_bias, 3.0]))
    s = ActionScaling.from_vehicle(VehicleParams())
    meta = {"action_scale": list(s.scale), "action_offset": list(s.offset)}
    tr = Tracker(
        ctx,
        Policy(actor, critic, NumpyMLP(actor.net, "tanh"), NumpyMLP(critic.net, "softplus"), meta),
        TrackerSettings(shield_enabled=False, governor=governor),
    )
    tr.set_candidates([LEFT])
    return tr


@pytest.mark.parametrize("speed, governed", [(10.0, True), (3.0, False)])
def test_the_tracker_slows_down_for_the_curve_of_the_chosen_path(speed, governed):
    i = int(np.argmax(np.abs(LEFT.curvature)))
    ego = np.array([LEFT.xy[i, 0], LEFT.xy[i, 1], speed, 0.0, LEFT.heading[i], 0.0])
    on = _flat_out_tracker(ON).step(ego, VehicleArrays.empty(), GREEN)
    off = _flat_out_tracker(OFF).step(ego, VehicleArrays.empty(), GREEN)
    assert off.command[1] > 1.0 and not off.governed  # the actor's own command: nearly full throttle
    assert on.raw_action[1] == pytest.approx(off.raw_action[1])  # the actor is the same, the command is not
    assert on.governed is governed
    if governed:  # 10 m/s where the limit is ~6.7 m/s: the governor's deceleration
        assert on.command[1] == pytest.approx(-ON.decel_mps2)
    else:
        assert on.command[1] == pytest.approx(off.command[1])


def test_the_networks_alone_run_without_shield_and_governor(tmp_path):
    from idc_training.evaluate import make_controller

    params = tmp_path / "tracker.yaml"
    params.write_text("tracker:\n  ros__parameters:\n    task: left\n    governor:\n      lateral_accel_mps2: 2.5\n")
    idc = make_controller("idc", SC, "left", None, str(params))
    alone = make_controller("idc-noshield", SC, "left", None, str(params))
    assert idc.settings.shield_enabled and idc.settings.governor.lateral_accel_mps2 == 2.5
    assert not alone.settings.shield_enabled and not alone.settings.governor.enabled_for("left")


def test_the_tracker_holds_the_steering_to_the_lateral_acceleration_bound_on_the_straight():
    ego = np.array([LEFT.xy[50, 0], LEFT.xy[50, 1], 8.0, 0.0, LEFT.heading[50], 0.0])  # the lead-in, 8 m/s
    on = _flat_out_tracker(ON, delta_bias=3.0).step(ego, VehicleArrays.empty(), GREEN)
    off = _flat_out_tracker(OFF, delta_bias=3.0).step(ego, VehicleArrays.empty(), GREEN)
    assert off.command[0] > 0.35  # the actor's hard left
    assert on.governed and on.command[0] == pytest.approx(math.atan(ON.lateral_accel_mps2 * WHEELBASE / 64.0))


def test_the_tracker_allows_the_correction_of_a_lateral_error_on_the_straight():
    # 2 m right of the lead-in at 8 m/s, the actor steers hard left: the bound is the pursuit arc back onto the
    # path, not the 2 m/s^2 bound (0.083 rad here; a bound of the path's curvature alone let one straight
    # episode in 100 leave the road)
    n = np.array([-math.sin(LEFT.heading[50]), math.cos(LEFT.heading[50])])
    xy = LEFT.xy[50] - 2.0 * n
    ego = np.array([xy[0], xy[1], 8.0, 0.0, LEFT.heading[50], 0.0])
    on = _flat_out_tracker(ON, delta_bias=3.0).step(ego, VehicleArrays.empty(), GREEN)
    want = pursuit_steering(8.0, float(LEFT.curvature[50]), -2.0, 0.0, WHEELBASE, ON.preview_s)
    assert on.governed and want > math.atan(ON.lateral_accel_mps2 * WHEELBASE / 64.0)
    assert on.command[0] == pytest.approx(want, rel=1e-3)


def test_the_governor_acts_only_on_its_tasks():
    i = int(np.argmax(np.abs(LEFT.curvature)))
    ego = np.array([LEFT.xy[i, 0], LEFT.xy[i, 1], 10.0, 0.0, LEFT.heading[i], 0.0])
    right_only = GovernorSettings(lateral_accel_mps2=2.0, tasks=("right",))
    assert not right_only.enabled_for("left") and right_only.enabled_for("right")
    d = _flat_out_tracker(right_only).step(ego, VehicleArrays.empty(), GREEN)
    assert not d.governed and d.command[1] > 1.0


@given(st.floats(0.0, 12.0), st.floats(-0.2, 0.2), st.floats(-3.0, 3.0), st.floats(-0.8, 0.8), st.floats(0.2, 2.0))
def test_the_stopping_condition_s_compiled_pursuit_equals_pursuit_steering(v, curvature, lateral, d_phi, lookahead_s):
    from idc_control.lateral_governor import MIN_LOOKAHEAD_M
    from idc_control.shield_kernels import pursuit_delta

    assert pursuit_delta(v, curvature, lateral, d_phi, WHEELBASE, lookahead_s, MIN_LOOKAHEAD_M) == pytest.approx(
        pursuit_steering(v, curvature, lateral, d_phi, WHEELBASE, lookahead_s), abs=1e-12
    )
