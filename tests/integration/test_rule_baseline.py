"""Rule-based baseline (speed-profile search + PID tracking): closed-loop behaviour on constructed situations,
limits on any input, and one SUMO episode through the evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from idc_control.constraints import ConstraintSettings, vehicle_distances
from idc_control.situation import VehicleArrays
from idc_control.vehicle import ego_step
from idc_planning.planner import pregenerated_paths
from idc_training.rule_based import RuleBasedController, RuleSettings, stop_profiles

COLLISION_M = ConstraintSettings().collision_distance_m
X_STRAIGHT = 5.625  # centre of the straight entry lane [m]
STOP_LINE_Y = -25.0


@pytest.fixture(scope="module")
def straight(crossroad):
    paths = pregenerated_paths(crossroad, "straight")
    return crossroad, paths


def controller(straight, settings: RuleSettings = RuleSettings()) -> RuleBasedController:
    sc, paths = straight
    c = RuleBasedController(sc, "straight", settings)
    c.set_candidates(paths)
    return c


def drive(c: RuleBasedController, ego, vehicles: VehicleArrays, light: str, steps: int):
    """Closed loop through F_ego; returns states (steps+1, 6), commands (steps, 2), nearest circle distance."""
    x = np.asarray(ego, float)
    states, cmds, nearest = [x], [], math.inf
    others = np.stack([vehicles.x, vehicles.y, vehicles.speed, vehicles.heading], -1)
    for _ in range(steps):
        d = c.step(x, vehicles, {c.ctx.signal_group: light})
        cmds.append(d.command)
        x = ego_step(x, d.command, c.ctx.vehicle)
        states.append(x)
        if len(others):
            nearest = min(nearest, float(vehicle_distances(x, others, ConstraintSettings()).min()))
    return np.array(states), np.array(cmds), nearest


def start(y: float, v: float, x: float = X_STRAIGHT) -> np.ndarray:
    return np.array([x, y, v, 0.0, math.pi / 2, 0.0])


def stationary(sc, x: float, y: float, route: str = "du") -> VehicleArrays:
    return VehicleArrays(
        np.array([x]), np.array([y]), np.array([math.pi / 2]), np.array([0.0]), np.array([sc.routes[route].index])
    )


def within_limits(cmds: np.ndarray, c: RuleBasedController) -> bool:
    p = c.ctx.vehicle
    return bool(
        np.all(np.isfinite(cmds))
        and np.all(np.abs(cmds[:, 0]) <= p.delta_max)
        and np.all(cmds[:, 1] >= p.a_min)
        and np.all(cmds[:, 1] <= p.a_max)
    )


def test_stops_behind_a_stationary_leader_short_of_collision(straight):
    c = controller(straight)
    states, cmds, nearest = drive(c, start(-60.0, 8.0), stationary(straight[0], X_STRAIGHT, -30.0), "green", 200)
    assert states[-1, 2] < 0.05, "it comes to rest"
    assert nearest > COLLISION_M + 0.2, f"kept {nearest:.2f} m, collision at {COLLISION_M} m"
    assert nearest < 8.0, "and it closes up instead of stopping far behind"
    assert within_limits(cmds, c)


def test_holds_at_the_stop_line_on_red_and_goes_on_green(straight):
    c = controller(straight)
    states, cmds, _ = drive(c, start(-60.0, 8.0), VehicleArrays.empty(), "red", 200)
    front = states[:, 1] + 0.5 * c.ctx.vehicle.length
    assert states[-1, 2] < 0.05 and front.max() <= STOP_LINE_Y, "stopped before the line, never past it"
    assert front[-1] > STOP_LINE_Y - 6.0, "close to the line"
    states, _, _ = drive(c, states[-1], VehicleArrays.empty(), "green", 60)
    assert states[-1, 1] > STOP_LINE_Y + 5.0, "drives on when the light turns green"


def test_accelerates_to_the_path_speed_on_an_empty_road(straight):
    c = controller(straight)
    states, cmds, _ = drive(c, start(-60.0, 0.0), VehicleArrays.empty(), "green", 80)
    assert states[-1, 2] == pytest.approx(8.0, abs=0.2)
    assert np.all(np.diff(states[:, 2]) >= -1e-6), "no braking on the way"
    assert within_limits(cmds, c)
    d = c.step(states[-1], VehicleArrays.empty(), {c.ctx.signal_group: "green"})
    n = c.settings.steps
    assert d.horizon.shape == (n + 1, 6) and d.command_horizon.shape == (n, 2)
    assert d.values.shape == (3,) and 0 <= d.chosen < 3 and d.chosen_id == c.paths[d.chosen].id
    assert d.shield_status == "disabled" and d.compute_s > 0.0


def test_tracks_a_lateral_offset_back_to_the_path(straight):
    c = controller(straight)
    states, cmds, _ = drive(c, start(-60.0, 5.0, x=X_STRAIGHT + 1.0), VehicleArrays.empty(), "green", 60)
    path = c.paths[c.chosen]
    err = path.lateral_error(states[:, :2])
    assert err[0] == pytest.approx(-1.0, abs=1e-6)  # right of the path
    assert abs(err[-1]) < 0.2, f"offset after 6 s: {err[-1]:.2f} m"
    assert err.max() < 0.3, "without a large overshoot"
    assert within_limits(cmds, c)


def test_stop_profiles_stop_where_they_should():
    t = np.arange(101) * 0.1
    v = stop_profiles(8.0, np.array([0.0, 20.0, 48.0]), np.array([8.0]), t, 1.5, 2.0, 3.0)[0]
    dist = (0.5 * (v[:, 1:] + v[:, :-1]) * 0.1).sum(-1)
    assert v[0, 1] == pytest.approx(8.0 - 0.3)  # distance 0: the full brake
    assert dist[1:] == pytest.approx([20.0, 48.0], abs=0.1)
    assert np.all(v[:, -1] == 0.0) and np.all(np.abs(np.diff(v, axis=-1)) <= 0.3 + 1e-9)


def test_non_finite_ego_gives_the_controlled_stop(straight):
    c = controller(straight)
    d = c.step(start(-40.0, 5.0, x=X_STRAIGHT + 0.8), VehicleArrays.empty(), {c.ctx.signal_group: "green"})
    assert d.command[0] > 0.0  # steering back to the left
    held = d.command[0]
    for bad in (np.full(6, np.nan), np.array([5.6, -40.0, np.inf, 0.0, 1.57, 0.0]), np.zeros(5)):
        s = c.step(bad, VehicleArrays.empty(), {})
        assert s.shield_status == "stop" and s.stop_reason
        assert s.command.tolist() == [held, c.ctx.vehicle.a_min]


finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf))


@hsettings(max_examples=60, deadline=None)
@given(
    ego=st.lists(st.one_of(finite, anything), min_size=6, max_size=6),
    near=st.lists(
        st.tuples(st.floats(-40, 40), st.floats(-60, 40), st.floats(-3.2, 3.2), st.floats(0, 12), st.integers(-1, 11)),
        max_size=6,
    ),
    junk=st.lists(st.tuples(anything, anything, anything, anything), max_size=2),
    light=st.sampled_from(["red", "yellow", "green", None]),
)
def test_command_is_finite_and_within_limits_for_any_input(straight, ego, near, junk, light):
    c = controller(straight)
    rows = [(x, y, h, v, r) for x, y, h, v, r in near] + [(x, y, h, v, 0) for x, y, h, v in junk]
    arr = np.array(rows, float).reshape(-1, 5)
    veh = VehicleArrays(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4].astype(int))
    lights = {} if light is None else {c.ctx.signal_group: light}
    # a plausible state first (so steering is held from a real command), then the fuzzed one
    for x in (start(-45.0, 6.0), np.array(ego, float), start(-20.0, 3.0, x=4.0)):
        d = c.step(x, veh, lights)
        assert within_limits(d.command[None], c), d.command
        assert np.all(np.isfinite(d.command_horizon)) and within_limits(d.command_horizon, c)


def test_the_evaluation_knows_the_rule_controller(crossroad):
    from idc_training.cli import build_parser
    from idc_training.evaluate import make_controller

    assert isinstance(make_controller("rule", crossroad, "left", None), RuleBasedController)
    with pytest.raises(ValueError, match="rule"):
        make_controller("nonsense", crossroad, "left", None)
    args = build_parser().parse_args(["evaluate", "--controller", "rule", "--out", "x"])
    assert args.controller == "rule"


def test_one_sumo_episode_through_the_evaluation(tmp_path, monkeypatch):
    import json

    from idc_training.evaluate import evaluate

    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    s = evaluate(
        "crossroad",
        ["straight"],
        "rule",
        episodes=1,
        seed=3,
        out=tmp_path / "ev",
        workers=1,
        max_steps=60,
        progress=False,
    )
    rec = json.loads((tmp_path / "ev" / "episodes.jsonl").read_text().splitlines()[0])
    assert s["overall"]["episodes"] == 1 and rec["controller"] == "rule"
    assert rec["outcome"] in {"passed", "collision", "off_road", "red_light", "timeout"}
    assert set(rec["shield"]) <= {"disabled", "stop"}
    a = np.asarray(rec["a_lon"])
    assert np.all(np.isfinite(a)) and np.all((a >= -3.0) & (a <= 1.5))
    assert s["overall"]["failures"] == 0  # every decision well under 1 s
