"""SUMO network generation (netconvert, no simulation) and the SUMO <-> map conversions."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idc_bridge import sumo_net
from idc_bridge.sumo_sim import map_to_sumo, rectangles_overlap, sumo_to_map
from idc_planning.scenario import wrap_angle


@pytest.fixture(scope="module")
def built(scenarios, tmp_path_factory):
    root = tmp_path_factory.mktemp("sumo")
    return {name: (sc, sumo_net.build_network(sc, root)) for name, sc in scenarios.items()}


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_lane_centrelines_match_scenario(built, name):
    sc, files = built[name]
    shapes = sumo_net.lane_shapes(files.net)
    for lane_id, lane in sc.lanes.items():
        shp = shapes[sumo_net.sumo_lane_id(sc, lane_id)]
        assert np.linalg.norm(shp[0] - lane.start) < 0.05, lane_id
        assert np.linalg.norm(shp[-1] - lane.end) < 0.05, lane_id
        # every shape point lies on the centreline (straight lanes)
        d = lane.direction
        lateral = (shp - lane.start) @ np.array([-d[1], d[0]])
        assert np.all(np.abs(lateral) < 0.05), lane_id
    # lane widths
    root = ET.parse(files.net).getroot()
    for ln in root.iter("lane"):
        lid = sumo_net.scenario_lane_id(sc, ln.get("id"))
        if lid is not None:
            assert float(ln.get("width")) == pytest.approx(sc.lanes[lid].width_m)


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_lane_index_mapping(built, name):
    sc, _ = built[name]
    for lane_id, _ in sc.lanes.items():
        sid = sumo_net.sumo_lane_id(sc, lane_id)
        assert sumo_net.scenario_lane_id(sc, sid) == lane_id
    # SUMO lane 0 is the kerb lane: the outermost of our lanes
    arm = sc.spec.arms[0]
    assert sumo_net.sumo_lane_index(sc, f"{arm.id}_in_{len(arm.lanes_in) - 1}") == 0


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_every_movement_connected_to_its_target_arm(built, name):
    sc, files = built[name]
    links = files.load_meta()["links"]
    got = {(lk["from"], lk["fromLane"], lk["to"]) for lk in links}
    for lane_id, lane in sc.lanes.items():
        if not lane.inbound:
            continue
        for m in lane.movements:
            to = sc.target_arm(lane.arm, m)
            assert (sumo_net.in_edge(lane.arm), sumo_net.sumo_lane_index(sc, lane_id), sumo_net.out_edge(to)) in got
    # right turns end in the kerb-side lane
    for mov, lin, lout in sumo_net.connections(sc):
        if mov == "right" and sc.lanes[lin].index == len(sc.arms[sc.lanes[lin].arm].lanes_in) - 1:
            assert sumo_net.sumo_lane_index(sc, lout) == 0


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_tls_program_follows_plan(built, name):
    sc, files = built[name]
    links = files.load_meta()["links"]
    tl = ET.parse(files.tls).getroot().find("tlLogic")
    phases = tl.findall("phase")
    assert len(phases) == len(sc.spec.signals.plan)
    code = {"G": "green", "g": "green", "y": "yellow", "r": "red"}
    for ph, plan in zip(phases, sc.spec.signals.plan):
        assert float(ph.get("duration")) == pytest.approx(plan.duration_s)
        for lk, ch in zip(links, ph.get("state")):
            _, mov, group = sumo_net.link_movement(sc, lk)
            assert code[ch] == plan.states[group]
            if ch == "g":
                assert mov in ("left", "right")  # only turns yield
    # the permissive left turns yield in their green phase
    first = phases[0].get("state")
    lefts = [
        i
        for i, lk in enumerate(links)
        if sumo_net.link_movement(sc, lk)[1] == "left"
        and sc.spec.signals.plan[0].states[sumo_net.link_movement(sc, lk)[2]] == "green"
    ]
    assert lefts and all(first[i] == "g" for i in lefts)


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_routes_and_flows(built, name):
    sc, files = built[name]
    root = ET.parse(files.routes).getroot()
    routes = {r.get("id"): r.get("edges").split() for r in root.iter("route")}
    assert set(routes) == set(sc.routes)
    for code, r in sc.routes.items():
        assert routes[code] == [sumo_net.in_edge(r.from_arm), sumo_net.out_edge(r.to_arm)]
    flows = list(root.iter("flow"))
    assert len(flows) == sum(len(r.entry_lanes) for r in sc.routes.values())
    for f in flows:
        r = sc.routes[f.get("route")]
        lanes = {str(sumo_net.sumo_lane_index(sc, ln)) for ln in r.entry_lanes}
        assert f.get("departLane") in lanes
        vph = sc.spec.traffic.route_overrides.get(r.code, sc.spec.traffic.veh_per_hour_per_lane)
        assert float(f.get("vehsPerHour")) == pytest.approx(vph)
    car = next(v for v in root.iter("vType") if v.get("id") == sumo_net.CAR_TYPE)
    v = sc.spec.traffic.vehicle
    assert car.get("carFollowModel") == "Krauss"
    assert car.get("laneChangeModel") in ("LC2013", "SL2015")
    assert float(car.get("length")) == v.length_m and float(car.get("maxSpeed")) == v.max_speed_mps
    # left-turners clear the junction (no deadlock in the box); straight/right use their own probability
    types = {t.get("id"): float(t.get("jmIgnoreJunctionFoeProb")) for t in root.iter("vType") if t.get("id") != "ego"}
    through = v.junction_foe_ignore_prob if v.through_foe_ignore_prob is None else v.through_foe_ignore_prob
    assert types == {sumo_net.CAR_TYPE: through, sumo_net.LEFT_CAR_TYPE: v.junction_foe_ignore_prob}
    for f in flows:
        left = sc.routes[f.get("route")].movement == "left"
        assert f.get("type") == (sumo_net.LEFT_CAR_TYPE if left else sumo_net.CAR_TYPE)


def test_through_traffic_gets_its_own_junction_foe_probability(scenarios, tmp_path):
    from dataclasses import replace

    sc = scenarios["crossroad"]
    veh = replace(sc.spec.traffic.vehicle, through_foe_ignore_prob=0.0)
    sc2 = replace(sc, spec=replace(sc.spec, traffic=replace(sc.spec.traffic, vehicle=veh)))
    root = ET.parse(sumo_net.build_network(sc2, tmp_path).routes).getroot()
    types = {t.get("id"): float(t.get("jmIgnoreJunctionFoeProb")) for t in root.iter("vType") if t.get("id") != "ego"}
    assert types == {sumo_net.CAR_TYPE: 0.0, sumo_net.LEFT_CAR_TYPE: 1.0}


def test_cache_reuse_and_key(scenarios, tmp_path, monkeypatch):
    sc = scenarios["crossroad"]
    a = sumo_net.build_network(sc, tmp_path)
    mtime = a.net.stat().st_mtime_ns
    b = sumo_net.build_network(sc, tmp_path)
    assert a.folder == b.folder and b.net.stat().st_mtime_ns == mtime
    assert a.folder.name.startswith(f"{sc.name}-")
    c = sumo_net.build_network(sc, tmp_path, flow_scale=0.5)
    assert c.folder != a.folder
    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "env"))
    assert sumo_net.default_cache_root() == tmp_path / "env"
    assert sumo_net.build_network(sc).folder.parent == tmp_path / "env"


def test_tls_file_leads_by_one_step(built):
    sc, files = built["crossroad"]
    p = sumo_net.tls_file(files, sc, 0.1)
    off = float(ET.parse(p).getroot().find("tlLogic").get("offset"))
    assert off == pytest.approx((-sc.spec.signals.offset_s - 0.1) % sc.cycle_s)


# ----------------------------------------------------------------------------------- conversions


def test_sumo_to_map_known_values():
    x, y, h = sumo_to_map(0.0, 10.0, 0.0, 4.8)
    assert (x, y) == pytest.approx((0.0, 7.6)) and h == pytest.approx(math.pi / 2)
    x, y, h = sumo_to_map(10.0, 0.0, 90.0, 4.0)  # heading east
    assert (x, y, h) == pytest.approx((8.0, 0.0, 0.0), abs=1e-12)
    x, y, h = sumo_to_map(0.0, 0.0, 270.0, 4.0)  # heading west: +pi, not -pi
    assert h == pytest.approx(math.pi) and x == pytest.approx(2.0)
    xf, yf, ang = map_to_sumo(0.0, 7.6, math.pi / 2, 4.8)
    assert (xf, yf, ang) == pytest.approx((0.0, 10.0, 0.0), abs=1e-12)


def test_conversion_vectorized():
    xf = np.array([0.0, 10.0])
    yf = np.array([10.0, 0.0])
    ang = np.array([0.0, 90.0])
    x, y, h = sumo_to_map(xf, yf, ang, np.array([4.8, 4.0]))
    np.testing.assert_allclose(x, [0.0, 8.0], atol=1e-12)
    np.testing.assert_allclose(y, [7.6, 0.0], atol=1e-12)
    np.testing.assert_allclose(h, [math.pi / 2, 0.0], atol=1e-12)


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(x=finite, y=finite, heading=st.floats(-10, 10), length=st.floats(0.5, 20))
def test_conversion_round_trip(x, y, heading, length):
    xf, yf, ang = map_to_sumo(x, y, heading, length)
    assert 0.0 <= ang < 360.0
    x2, y2, h2 = sumo_to_map(xf, yf, ang, length)
    assert x2 == pytest.approx(x, abs=1e-9) and y2 == pytest.approx(y, abs=1e-9)
    assert abs(wrap_angle(h2 - heading)) < 1e-9
    assert -math.pi < h2 <= math.pi


# ----------------------------------------------------------------------------------- rectangles


def test_rectangles_touching_overlapping_separated():
    L, W = 4.8, 2.0
    xs = np.array([4.8, 4.0, 4.81, 0.0, 0.0, 0.0])
    ys = np.array([0.0, 0.5, 0.0, 2.0, 2.01, 0.0])
    hs = np.zeros(6)
    hit = rectangles_overlap(0.0, 0.0, 0.0, L, W, xs, ys, hs, np.full(6, L), np.full(6, W))
    assert hit.tolist() == [True, True, False, True, False, True]


def test_rectangles_rotated():
    # a vehicle across the ego's nose, rotated 90 deg: its half-width 1.0 reaches back to the ego's front (x=2.4)
    hit = rectangles_overlap(0.0, 0.0, 0.0, 4.8, 2.0, [3.4, 3.45], [0.0, 0.0], [math.pi / 2] * 2, [4.8] * 2, [2.0] * 2)
    assert hit.tolist() == [True, False]


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-10, 10), y=st.floats(-10, 10), h=st.floats(-4, 4), h0=st.floats(-4, 4))
def test_rectangles_symmetric(x, y, h, h0):
    a = rectangles_overlap(0.0, 0.0, h0, 4.8, 2.0, [x], [y], [h], [4.5], [1.8])[0]
    b = rectangles_overlap(x, y, h, 4.5, 1.8, [0.0], [0.0], [h0], [4.8], [2.0])[0]
    assert a == b


def test_through_traffic_can_ignore_left_turners(scenarios, tmp_path):
    """The crossroad's through flows carry SUMO's junctionModel.ignoreTypes = the left-turners' vType; left flows
    do not (they keep yielding to oncoming traffic)."""
    sc = scenarios["crossroad"]
    assert sc.spec.traffic.vehicle.through_ignores_left_turners
    root = ET.parse(sumo_net.build_network(sc, tmp_path).routes).getroot()
    for f in root.iter("flow"):
        params = {p.get("key"): p.get("value") for p in f.iter("param")}
        if f.get("type") == sumo_net.CAR_TYPE:
            assert params == {"junctionModel.ignoreTypes": sumo_net.LEFT_CAR_TYPE}
        else:
            assert params == {}


def test_a_driver_brakes_for_an_ego_in_its_corridor_within_its_stopping_reach():
    import math

    from idc_bridge.sumo_sim import ego_in_the_way
    from idc_control.situation import VehicleArrays

    # four eastbound drivers at 8 m/s (y = 0) and one in the next lane; decel 4.5, reaction 1 s, gap 2.5:
    # reach 7.1 + 8 + 2.5 = 17.6 m bumper to ego footprint
    x = np.array([-30.0, -15.0, 5.0, -15.0, -15.0])
    y = np.array([0.0, 0.0, 0.0, 3.75, 0.0])
    n = len(x)
    traffic = VehicleArrays(
        x, y, np.zeros(n), np.full(n, 8.0), np.zeros(n, dtype=int), np.full(n, 4.8), np.full(n, 2.0)
    )
    standing = (0.0, 0.0, math.pi / 2, 0.0)  # across the lane at the origin
    got = ego_in_the_way(standing, 4.8, 2.0, traffic, np.zeros(n), 4.5, 1.0, 2.5)
    # 30 m back: 26.6 m to go, later; 15 m: 11.6 m, brake; ahead of the ego: no; next lane: no
    assert got.tolist() == [False, True, False, False, True]
    ahead = (0.0, 0.0, 0.0, 8.0)  # the ego driving away in their lane at their speed: reach min_gap only
    assert not ego_in_the_way(ahead, 4.8, 2.0, traffic, np.zeros(n), 4.5, 1.0, 2.5)[1]
    # a driver turning left on a 15 m arc: the ego stands on the arc 10 m on (3.3 m to its left), not ahead
    turning = VehicleArrays(
        np.array([-10.0]),
        np.array([0.0]),
        np.zeros(1),
        np.array([5.0]),
        np.zeros(1, dtype=int),
        np.full(1, 4.8),
        np.full(1, 2.0),
    )
    on_arc = (0.0, 15.0 - math.sqrt(15.0**2 - 10.0**2), 0.6, 0.0)
    assert ego_in_the_way(on_arc, 4.8, 2.0, turning, np.array([1 / 15.0]), 4.5, 1.0, 2.5)[0]
    assert not ego_in_the_way(on_arc, 4.8, 2.0, turning, np.zeros(1), 4.5, 1.0, 2.5)[0]


def test_with_a_lookahead_a_driver_brakes_for_an_ego_creeping_into_its_lane():
    import math

    from idc_bridge.sumo_sim import ego_in_the_way
    from idc_control.situation import VehicleArrays

    # an eastbound driver at 6 m/s, 20 m back; the ego 5 m south of the lane's centre line, heading north
    traffic = VehicleArrays(
        np.array([-20.0]),
        np.array([0.0]),
        np.zeros(1),
        np.array([6.0]),
        np.zeros(1, dtype=int),
        np.full(1, 4.8),
        np.full(1, 2.0),
    )
    creeping = (0.0, -5.0, math.pi / 2, 2.0)  # 2 m/s: 0.7 m into the corridor (half width 1 + 2.4 + 0.3) in 1 s
    standing = (0.0, -5.0, math.pi / 2, 0.0)
    args = (4.8, 2.0, traffic, np.zeros(1), 4.5, 1.0, 2.5)
    assert not ego_in_the_way(creeping, *args)[0]  # not in its corridor yet
    assert ego_in_the_way(creeping, *args, lookahead_s=1.0)[0]
    assert not ego_in_the_way(standing, *args, lookahead_s=1.0)[0]  # a standing ego stays out of the lane
    assert not ego_in_the_way(creeping, *args, lookahead_s=0.5)[0]  # 1 m on: still outside
