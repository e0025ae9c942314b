"""The clairvoyant bound on cases whose fastest pass is known by hand, and on the scenario's paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idc_control.situation import TaskContext, VehicleArrays
from idc_control.right_of_way import yield_zones
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.clairvoyant import (
    DT,
    ClairvoyantSettings,
    Lattice,
    TrafficRecord,
    episode_bound,
    fastest_pass,
    path_bound,
)
from idc_training.evaluate import ratio_to_bound

A_MAX, A_MIN, V_MAX = 1.5, -3.0, 9.0
NO_CURVE = ClairvoyantSettings(lateral_accel_mps2=0.0)


def free_run_s(distance: float, v0: float = 0.0, a: float = A_MAX, v_max: float = V_MAX) -> float:
    """Closed form: time [s] to cover ``distance`` [m] from ``v0`` at ``a`` up to ``v_max``."""
    t1 = (v_max - v0) / a
    d1 = (v0 + v_max) / 2 * t1
    if distance <= d1:
        return (-v0 + math.sqrt(v0 * v0 + 2 * a * distance)) / a
    return t1 + (distance - d1) / v_max


def grid(distance: float, steps: int, boxes=()):
    """A lattice from 0 to ``distance`` [m] and its free grid over ``steps`` steps, blocked in the s-t boxes
    (s_lo, s_hi [m], t_lo, t_hi [s])."""
    lat = Lattice.build(0.0, distance, A_MIN, A_MAX, ClairvoyantSettings())
    s, t = lat.s(), np.arange(steps + 1) * DT
    free = np.ones((steps + 1, lat.n_cells), dtype=bool)
    for s_lo, s_hi, t_lo, t_hi in boxes:
        free[np.ix_((t >= t_lo - 1e-9) & (t <= t_hi + 1e-9), (s >= s_lo) & (s <= s_hi))] = False
    return lat, free


def run(lat, free, red=None, wall=None, distance=None, v0=0.0, profile=False):
    red = np.zeros(free.shape[0], dtype=bool) if red is None else red
    return fastest_pass(
        lat, lat.row(v0), free, red, None if wall is None else lat.cell(wall), lat.cell(distance), profile=profile
    )


def test_lattice_is_the_ego_models_own_step():
    lat = Lattice.build(0.0, 100.0, A_MIN, A_MAX, ClairvoyantSettings())
    assert (lat.dv, lat.up, lat.down) == pytest.approx((0.15, 1, 2))
    assert lat.v()[-1] == pytest.approx(V_MAX)
    assert lat.ds == pytest.approx(0.015)


def test_empty_road_from_standstill_is_the_closed_form():
    lat, free = grid(100.0, 300)
    r = run(lat, free, distance=100.0, profile=True)
    exact = free_run_s(100.0)  # 6 s to 9 m/s over 27 m, then 73 m at 9 m/s: 14.11 s
    assert exact == pytest.approx(14.111, abs=1e-3)
    # the discrete step passes at the first step beyond the line (<= dt later), the explicit position update
    # lags the continuous one by half a step
    assert exact <= r.time_s <= exact + 1.5 * DT
    assert r.v.max() == pytest.approx(V_MAX)
    assert np.all(np.diff(r.v) <= A_MAX * DT + 1e-9) and np.all(np.diff(r.v) >= A_MIN * DT - 1e-9)
    assert r.s[-1] > 100.0 >= r.s[-2]


def test_moving_start_and_a_short_distance_never_reaches_the_speed_limit():
    lat, free = grid(10.0, 100)
    r = run(lat, free, distance=10.0, v0=3.0)
    exact = free_run_s(10.0, v0=3.0)  # (-3 + sqrt(9 + 30)) / 1.5 = 2.16 s
    assert exact <= r.time_s <= exact + 1.5 * DT


def test_red_light_until_10_s_holds_the_ego_at_the_stop_line():
    lat, free = grid(60.0, 300)
    red = np.arange(301) * DT < 10.0 - 1e-9
    r = run(lat, free, red=red, wall=20.0, distance=60.0, profile=True)
    # best: stand, then full acceleration over the 20 m so as to reach the line at 10 s at sqrt(2 a 20) m/s
    v_line = math.sqrt(2 * A_MAX * 20.0)
    exact = 10.0 + free_run_s(40.0, v0=v_line)  # 14.50 s
    assert exact == pytest.approx(14.50, abs=0.01)
    assert exact - DT <= r.time_s <= exact + 2 * DT
    assert free_run_s(60.0) < r.time_s - 4.0  # the light costs it 4.8 s
    crossed = np.flatnonzero(r.s > 20.0)[0]
    assert crossed * DT > 10.0 - 1e-9  # never beyond the line while red
    assert r.v[crossed] > 7.0  # and through it at speed, not from a standstill


def test_yellow_holds_an_ego_that_can_stop_and_lets_one_go_that_cannot():
    lat, free = grid(60.0, 300)
    light = np.array(["yellow"] * 30 + ["red"] * 70 + ["green"] * 201)  # yellow 3 s, red until 10 s

    def crossing(v0, wall, decel):
        r = fastest_pass(
            lat, lat.row(v0), free, light, lat.cell(wall), lat.cell(60.0), profile=True, yellow_decel_mps2=decel
        )
        return int(np.flatnonzero(r.s > wall)[0]), r

    # 6 m/s, 20 m before the line: it could stop (6 m at 3 m/s^2), so it must, and waits for green
    k, r = crossing(6.0, 20.0, 3.0)
    assert k >= 101
    assert crossing(6.0, 20.0, 0.0)[0] < 30  # the judge alone would let it through at yellow
    # 9 m/s, 10 m before the line: it cannot stop (13.5 m), so it goes before red
    k, r = crossing(9.0, 10.0, 3.0)
    assert k < 30 and r.time_s < 7.0


def test_a_car_in_the_conflict_zone_over_3_to_6_s_is_passed_after():
    lat, free = grid(40.0, 200, boxes=[(20.0, 25.0, 3.0, 6.0)])
    r = run(lat, free, distance=40.0, profile=True)
    # before: impossible (6.75 m by 3 s); after: at the zone's start at 6 s at sqrt(2 a 20), then free
    exact = 6.0 + free_run_s(20.0, v0=math.sqrt(2 * A_MAX * 20.0))  # 8.28 s
    assert exact == pytest.approx(8.28, abs=0.01)
    assert exact - DT <= r.time_s <= exact + 2 * DT
    t = np.arange(len(r.s)) * DT
    in_zone = (r.s >= 20.0) & (r.s <= 25.0)
    assert not np.any(in_zone & (t >= 3.0) & (t <= 6.0))


def test_a_car_that_comes_later_is_passed_before():
    lat, free = grid(40.0, 200, boxes=[(20.0, 25.0, 6.0, 9.0)])
    r = run(lat, free, distance=40.0)
    exact = free_run_s(40.0)  # through the zone by 5.8 s: the car does not cost anything
    assert exact <= r.time_s <= exact + 1.5 * DT


def test_a_wall_that_never_opens_gives_no_bound():
    lat, free = grid(40.0, 200, boxes=[(20.0, 25.0, 0.0, 20.0)])
    assert run(lat, free, distance=40.0).steps is None


# ------------------------------------------------------------------------------------- on the scenario's paths


@pytest.fixture(scope="module")
def left():
    sc = load_scenario(resolve_config("scenarios/crossroad.yaml"))
    return sc, TaskContext(sc, "left"), pregenerated_paths(sc, "left")


def start_on(path, s):
    xy, heading, _ = path.at_arc_length(np.array([s]))
    return np.array([xy[0, 0], xy[0, 1], 0.0, 0.0, heading[0], 0.0])


def stop_s(ctx, path):
    return float(np.dot(ctx.entry_lane.end - path.xy[0], ctx.entry_lane.direction))


def traffic(steps, lights, vehicles=None):
    """A record over ``steps`` steps: ``vehicles(k)`` -> list of (id, x, y, heading, route index)."""
    rows = []
    for k in range(steps + 1):
        v = vehicles(k) if vehicles else []
        rows.append(
            VehicleArrays(
                np.array([r[1] for r in v], float),
                np.array([r[2] for r in v], float),
                np.array([r[3] for r in v], float),
                np.zeros(len(v)),
                np.array([r[4] for r in v], int),
                ids=[r[0] for r in v],
            )
        )
    return TrafficRecord.from_steps(rows, lights)


def test_empty_junction_at_green_is_the_closed_form_over_the_paths_distance(left):
    sc, ctx, paths = left
    p = paths[0]
    s0 = stop_s(ctx, p) - 20.0
    r = path_bound(ctx, p, start_on(p, s0), traffic(400, ["green"] * 401), NO_CURVE, profile=True)
    exit_lane = sc.lanes[ctx.spec.exit_lanes[0]]
    d_exit = exit_lane.direction
    s_pass = p.s[np.flatnonzero(p.xy @ d_exit - sc.arms[exit_lane.arm].stop_line_m > 10.0)[0]]
    exact = free_run_s(s_pass - s0)
    assert exact - DT <= r.time_s <= exact + 1.5 * DT
    # with the curve limit (2 m/s^2 on a 22 m radius: 6.6 m/s) it takes longer
    curved = path_bound(ctx, p, start_on(p, s0), traffic(400, ["green"] * 401), profile=True)
    assert curved.time_s > r.time_s + 0.5
    assert curved.v.max() == pytest.approx(V_MAX)  # on the straight lead-in


def test_red_then_green_on_the_path_waits_at_the_stop_line(left):
    sc, ctx, paths = left
    p = paths[1]
    s0 = stop_s(ctx, p) - 20.0
    lights = ["red"] * 100 + ["green"] * 301
    r = path_bound(ctx, p, start_on(p, s0), traffic(400, lights), NO_CURVE, profile=True)
    wall = stop_s(ctx, p) - 0.5 * ctx.vehicle.length + 0.5
    crossed = int(np.flatnonzero(r.s > wall)[0])
    assert crossed >= 101  # the step from 100 to 101 is the first at green
    green = path_bound(ctx, p, start_on(p, s0), traffic(400, ["green"] * 401), NO_CURVE)
    assert r.time_s > green.time_s + 3.0


def test_a_car_standing_in_the_box_blocks_until_it_leaves(left):
    sc, ctx, paths = left
    p = paths[0]
    s0 = stop_s(ctx, p) - 10.0
    xy, heading, _ = p.at_arc_length(np.array([stop_s(ctx, p) + 15.0]))
    car = ("car", xy[0, 0], xy[0, 1], heading[0] + 0.5, sc.routes["rd"].index)  # across the ego's arc
    rec = traffic(400, ["green"] * 401, lambda k: [car] if k * DT <= 6.0 else [])
    empty = traffic(400, ["green"] * 401)
    r = path_bound(ctx, p, start_on(p, s0), rec, NO_CURVE, profile=True)
    free = path_bound(ctx, p, start_on(p, s0), empty, NO_CURVE)
    assert r.time_s > free.time_s
    # the ego reached the car's place only after 6 s
    t_there = np.flatnonzero(r.s >= stop_s(ctx, p) + 15.0)[0] * DT
    assert t_there > 6.0
    # a car that never leaves: no bound on this path
    stuck = traffic(400, ["green"] * 401, lambda k: [car])
    assert path_bound(ctx, p, start_on(p, s0), stuck, NO_CURVE).steps is None


def test_a_follower_in_the_own_lane_is_no_obstacle(left):
    sc, ctx, paths = left
    p = paths[0]
    s0 = stop_s(ctx, p) - 20.0

    def follower(k):  # starts 8 m behind the ego and drives through its place at 9 m/s (the ego is not there)
        xy, heading, _ = p.at_arc_length(np.array([s0 - 8.0 + 0.9 * k]))
        return [("f", xy[0, 0], xy[0, 1], heading[0], ctx.route.index)]

    rec = traffic(300, ["green"] * 301, follower)
    empty = traffic(300, ["green"] * 301)
    assert (
        path_bound(ctx, p, start_on(p, s0), rec, NO_CURVE).steps
        == path_bound(ctx, p, start_on(p, s0), empty, NO_CURVE).steps
    )


def test_the_left_turn_keeps_out_of_the_oncoming_strip_before_an_oncoming_car(left):
    sc, ctx, paths = left
    p = paths[0]
    z = yield_zones(ctx, p.arrays)[0]
    s0 = stop_s(ctx, p) - 5.0
    arrive = 45  # the oncoming car's centre is yield_clearance_m before the crossing at step 45 (4.5 s)

    def oncoming(k):  # an oncoming straight car (ud) at 8 m/s: in the strip over steps 45..56, where the ego
        # on an empty road would be over steps 52..67
        along = z.cross_along - ctx.settings.yield_clearance_m + 0.8 * (k - arrive)
        x, y = z.origin + z.direction * along
        return [("ud", x, y, math.atan2(z.direction[1], z.direction[0]), z.route_index)]

    rec = traffic(400, ["green"] * 401, oncoming)
    r = path_bound(ctx, p, start_on(p, s0), rec, NO_CURVE, profile=True)
    in_strip = (r.s >= z.s_in) & (r.s <= z.s_out)
    k = np.arange(len(r.s))
    gone = arrive + int(math.ceil(2 * ctx.settings.yield_clearance_m / 0.8))
    assert not np.any(in_strip & (k >= arrive - 10) & (k <= gone - 1))  # yield_gap_s = 1 s before it arrives
    assert r.time_s > path_bound(ctx, p, start_on(p, s0), traffic(400, ["green"] * 401), NO_CURVE).time_s


def test_episode_bound_takes_the_fastest_path_and_the_ratio(left):
    sc, ctx, paths = left
    ego0 = start_on(paths[0], stop_s(ctx, paths[0]) - 20.0)
    b = episode_bound(ctx, paths, ego0, traffic(400, ["green"] * 401))
    each = [path_bound(ctx, p, ego0, traffic(400, ["green"] * 401)).time_s for p in paths]
    assert b["clairvoyant_s"] == pytest.approx(min(each))
    assert b["clairvoyant_path"] == int(np.argmin(each))
    none = episode_bound(ctx, paths, ego0, traffic(20, ["green"] * 21))  # 2 s are not enough
    assert none == {"clairvoyant_s": None, "clairvoyant_path": None}
    recs = [
        {"passed": True, "time_to_pass_s": 20.0, "clairvoyant_s": 10.0},
        {"passed": True, "time_to_pass_s": 30.0, "clairvoyant_s": 20.0},
        {"passed": False, "time_to_pass_s": None, "clairvoyant_s": 10.0},
        {"passed": True, "time_to_pass_s": 30.0, "clairvoyant_s": None},
    ]
    out = ratio_to_bound(recs)
    assert out["time_to_pass_over_bound_mean"] == pytest.approx(1.75)
    assert out["time_to_pass_over_bound_max"] == pytest.approx(2.0)
    assert out["episodes_with_bound"] == 2
    assert out["clairvoyant_mean_s"] == pytest.approx(40.0 / 3)


def test_bad_lattice_input_is_refused():
    with pytest.raises(ValueError, match="a_min < 0 < a_max"):
        Lattice.build(0.0, 10.0, 0.0, 1.5, ClairvoyantSettings())
    with pytest.raises(ValueError, match="ahead of the start"):
        Lattice.build(10.0, 5.0, -3.0, 1.5, ClairvoyantSettings())
    lat = Lattice.build(0.0, 10.0, -3.0, 1.5, ClairvoyantSettings())
    with pytest.raises(ValueError, match="columns"):
        fastest_pass(lat, 0, np.ones((5, 3), bool), np.zeros(5, bool), None, 10)


def test_the_search_reads_the_traffic_only_as_far_as_it_needs(left):
    from idc_training.clairvoyant import CHUNK_STEPS

    sc, ctx, paths = left
    calls = []

    def more():  # an empty road, one step at a time
        calls.append(1)
        return VehicleArrays.empty(), "green"

    rec = TrafficRecord([VehicleArrays.empty()], ["green"], more, limit=1200)
    ego0 = start_on(paths[0], stop_s(ctx, paths[0]) - 20.0)
    b = episode_bound(ctx, paths, ego0, rec)
    steps = round(b["clairvoyant_s"] / DT)
    assert steps < 200
    assert steps <= len(calls) <= steps + CHUNK_STEPS + round(ctx.settings.yield_gap_s / DT)
    with pytest.raises(ValueError, match="2 vehicle steps but 1 light states"):
        TrafficRecord([VehicleArrays.empty()] * 2, ["green"])
