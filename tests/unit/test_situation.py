"""Observation encoder: slot selection, ordering, padding, red-light vehicles, layout, numpy == torch."""

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idc_control.situation import (
    FOLLOWER_CONE_RAD,
    FOLLOWER_LATERAL_M,
    EncoderSettings,
    TaskContext,
    VehicleArrays,
    build_situation,
    nearby_slots,
    nearby_vehicles,
    queue_ahead,
    vehicle_fields,
)
from idc_control.right_of_way import yield_zones
from idc_control.encoder import encode
from idc_planning.path import stack_paths
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from traffic_strategies import ego_st, vehicle_arrays, vehicle_st

SC = load_scenario(resolve_config("crossroad"))


@pytest.fixture(scope="module")
def crossroad():
    return SC


def _ctx(sc, task="left"):
    ctx = TaskContext(sc, task)
    return ctx, stack_paths(pregenerated_paths(sc, task))


def _vehicles(sc, rows):
    """rows: (route_code, x, y, heading, speed)."""
    if not rows:
        return VehicleArrays.empty()
    r = np.array([sc.routes[c].index for c, *_ in rows])
    a = np.array([row[1:] for row in rows], dtype=float)
    return VehicleArrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], r)


def test_layout_names_every_slot(crossroad):
    ctx, _ = _ctx(crossroad)
    names = ctx.layout.names
    assert len(names) == ctx.layout.dim == 6 + 4 * (12 + 2) + 3 + 3  # the authors' 8 vehicles + 2 lu + 2 rd
    assert names[:6] == ("ego.v_lon", "ego.v_lat", "ego.omega", "ego.x", "ego.y", "ego.phi")
    assert names[6:10] == ("dl0.x", "dl0.y", "dl0.v", "dl0.phi")
    assert "ud1.phi" in names and "lu1.phi" in names and "rd1.phi" in names and "red1.x" in names
    assert names[-6] == "ref.delta_p"
    assert ctx.slots.route[8:] == ("lu", "lu", "rd", "rd", "red", "red")
    for task, n_veh in (("straight", 9 + 2), ("right", 5)):  # straight: the authors' 9 + 2 dr
        c, _ = _ctx(crossroad, task)
        assert c.n_interested == n_veh


def test_selection_orders_filters_and_pads(crossroad):
    _, arrays = _ctx(crossroad)
    ctx = TaskContext(crossroad, "left", EncoderSettings(yield_wall=False))  # red slots: placeholders here
    ego = np.array([1.875, -40.0, 5.0, 0.0, math.pi / 2, 0.0])
    veh = _vehicles(
        crossroad,
        [
            ("ud", -5.625, 10.0, -math.pi / 2, 6.0),  # opposing straight, 50.5 m from the ego
            ("ud", -5.625, 30.0, -math.pi / 2, 6.0),  # further
            ("ud", -5.625, 5.0, -math.pi / 2, 6.0),  # nearest ud
            ("ud", -5.625, 90.0, -math.pi / 2, 6.0),  # 65 m upstream of its stop line: not relevant
            ("ud", -5.625, -60.0, -math.pi / 2, 6.0),  # 35 m past its exit line: not relevant
            ("rl", 10.0, 5.625, math.pi, 5.0),  # a route the left task does not watch
            ("dl", 1.875, -30.0, math.pi / 2, 4.0),  # leader on the ego's lane
        ],
    )
    sit = build_situation(ctx, ego, veh, {"ns": "green"}, arrays, 0)
    slots = dict(zip(range(10), ctx.slots.route))
    assert slots[4] == "ud" and slots[5] == "ud"
    np.testing.assert_allclose(sit.others[4], [-5.625, 5.0, 6.0, -math.pi / 2])
    np.testing.assert_allclose(sit.others[5], [-5.625, 10.0, 6.0, -math.pi / 2])
    np.testing.assert_allclose(sit.others[0], [1.875, -30.0, 4.0, math.pi / 2])
    # empty dl1, du, ul, lu, rd and both red-light slots hold stationary placeholders outside the relevant area
    for j in (1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13):
        assert sit.others[j, 2] == 0.0
        np.testing.assert_allclose(sit.others[j, :2], ctx.slots.placeholder_xy[j])
    lane = crossroad.lanes["south_in_1"]  # du placeholder: 70 m upstream of the south stop line
    np.testing.assert_allclose(ctx.slots.placeholder_xy[2], [lane.end[0], -25.0 - 70.0])


def test_red_light_virtual_vehicles(crossroad):
    ctx, arrays = _ctx(crossroad)
    r = ctx.slots.route.index("red")  # the red-light slots follow the interested groups
    ego = np.array([1.875, -40.0, 5.0, 0.0, math.pi / 2, 0.0])
    red = build_situation(ctx, ego, VehicleArrays.empty(), {"ns": "red"}, arrays, 0)
    np.testing.assert_allclose(red.others[r], [1.875, -22.6, 0.0, math.pi / 2])
    np.testing.assert_allclose(red.others[r + 1], [5.625, -22.6, 0.0, math.pi / 2])
    green = build_situation(ctx, ego, VehicleArrays.empty(), {"ns": "green"}, arrays, 0)
    np.testing.assert_allclose(green.others[r:, :2], ctx.slots.placeholder_xy[r:])
    missing = build_situation(ctx, ego, VehicleArrays.empty(), {}, arrays, 0)
    np.testing.assert_allclose(missing.others[r:], red.others[r:])  # unknown light = red
    # yellow: a wall only while the ego can still stop at 3 m/s^2 (12.6 m front gap, 5 m/s needs 4.2 m)
    yellow = build_situation(ctx, ego, VehicleArrays.empty(), {"ns": "yellow"}, arrays, 0)
    np.testing.assert_allclose(yellow.others[r:], red.others[r:])
    fast = ego.copy()
    fast[1], fast[2] = -30.0, 8.0  # 2.6 m front gap, 10.7 m needed
    yellow_fast = build_situation(ctx, fast, VehicleArrays.empty(), {"ns": "yellow"}, arrays, 0)
    np.testing.assert_allclose(yellow_fast.others[r:, :2], ctx.slots.placeholder_xy[r:])
    inside = ego.copy()
    inside[1] = -20.0  # already past the stop line: no wall behind the ego
    red_inside = build_situation(ctx, inside, VehicleArrays.empty(), {"ns": "red"}, arrays, 0)
    np.testing.assert_allclose(red_inside.others[r:, :2], ctx.slots.placeholder_xy[r:])


def test_observation_numpy_equals_torch_and_ref_errors(crossroad):
    ctx, arrays = _ctx(crossroad)
    ego = np.array([1.875 + 0.5, -40.0, 5.0, 0.1, math.pi / 2 + 0.05, 0.02])
    sit = build_situation(ctx, ego, VehicleArrays.empty(), {"ns": "red"}, arrays, 1)
    obs = encode(ctx, sit, arrays)
    raw = obs / ctx.layout.scale
    assert raw[ctx.layout.index("ref.delta_p")] == pytest.approx(-0.5)  # right of the path
    assert raw[ctx.layout.index("ref.delta_phi")] == pytest.approx(0.05)
    assert raw[ctx.layout.index("ref.delta_v")] == pytest.approx(-3.0)
    t = lambda a, dt=torch.float64: torch.as_tensor(a, dtype=dt)  # noqa: E731
    from idc_control.situation import Situation

    tarr = arrays.to(lambda a: torch.as_tensor(a, dtype=torch.float64 if a.dtype.kind == "f" else torch.long))
    tsit = Situation(
        t(sit.ego[None]),
        t(sit.others[None]),
        t(sit.curvature[None]),
        torch.tensor([int(sit.path_index)]),
        torch.tensor([int(sit.segment)]),
    )
    np.testing.assert_allclose(encode(ctx, tsit, tarr).numpy()[0], obs, atol=1e-9)


def test_ego_frame_observation_carries_no_map_position(crossroad):
    """frame: ego. A leader 10 m ahead and 0.5 m left, an oncoming car, empty slots and red-light slots: slots
    read ahead / left / speed / relative heading, empty ones the fixed row; moving the ego and the two cars
    together along the lead-in changes no input before the reference errors and path previews (which read the
    path ahead), and numpy equals torch, with finite gradients."""
    from idc_control.situation import Situation

    ctx = TaskContext(crossroad, "left", EncoderSettings(frame="ego"))
    arrays = stack_paths(pregenerated_paths(crossroad, "left"))
    names = ctx.layout.names
    assert names[:4] == ("ego.v_lon", "ego.v_lat", "ego.omega", "ego.phi") and "ego.x" not in names
    assert names[4:8] == ("dl0.dx", "dl0.dy", "dl0.v", "dl0.dphi") and len(names) == 4 + 4 * 14 + 6

    def obs_at(y):
        ego = np.array([1.875, y, 5.0, 0.0, math.pi / 2, 0.0])
        veh = _vehicles(crossroad, [("dl", 1.875 - 0.5, y + 10.0, math.pi / 2 + 0.1, 4.0)])
        sit = build_situation(ctx, ego, veh, {"ns": "green"}, arrays, 0)
        return sit, encode(ctx, sit, arrays) / ctx.layout.scale

    sit, raw = obs_at(-45.0)
    np.testing.assert_allclose(raw[4:8], [10.0, 0.5, 4.0, 0.1], atol=1e-12)
    empty = ctx.empty_slot_ego_frame
    np.testing.assert_allclose(empty, [-70.0, 0.0, 0.0, 0.0])
    for j in range(1, ctx.layout.n_slots):  # dl1 ... red1: all empty at green without other traffic
        np.testing.assert_allclose(raw[4 + 4 * j : 8 + 4 * j], empty)
    _, raw2 = obs_at(-38.0)
    np.testing.assert_allclose(raw2[:-6], raw[:-6], atol=1e-9)  # 7 m further on: the same ego and slots
    assert raw2[ctx.layout.index("preview.20m")] != raw[ctx.layout.index("preview.20m")]  # the turn comes nearer
    # torch: same numbers; gradients through the moving slot, none through the empty ones
    tarr = arrays.to(lambda a: torch.as_tensor(a, dtype=torch.float64 if a.dtype.kind == "f" else torch.long))
    others = torch.as_tensor(sit.others[None], dtype=torch.float64).requires_grad_(True)
    tsit = Situation(
        torch.as_tensor(sit.ego[None]),
        others,
        torch.as_tensor(sit.curvature[None]),
        torch.tensor([int(sit.path_index)]),
        torch.tensor([int(sit.segment)]),
    )
    tobs = encode(ctx, tsit, tarr)
    np.testing.assert_allclose(tobs.detach().numpy()[0] / ctx.layout.scale, raw, atol=1e-9)
    tobs.sum().backward()
    g = others.grad[0]
    assert torch.isfinite(g).all() and g[0].abs().sum() > 0 and g[1:].abs().sum() == 0


def test_map_frame_checkpoint_is_refused_by_an_ego_frame_encoder(crossroad, tmp_path):
    from idc_control.checkpoint import CheckpointError, check_contract, contract

    from idc_control.vehicle import ActionScaling

    meta = contract(TaskContext(crossroad, "left"), (8, 8), ActionScaling())
    with pytest.raises(CheckpointError, match=r"entry 3 \('ego.x' in the checkpoint, 'ego.phi' here"):
        check_contract(meta, TaskContext(crossroad, "left", EncoderSettings(frame="ego")), "left.pt")


def test_own_route_slots_can_take_leaders_only(crossroad):
    from dataclasses import replace as dc_replace

    ctx, arrays = _ctx(crossroad)
    lead_ctx = TaskContext(crossroad, "left", dc_replace(EncoderSettings(), own_route_leaders_only=True))
    ego = np.array([1.875, -40.0, 5.0, 0.0, math.pi / 2, 0.0])
    veh = _vehicles(
        crossroad,
        [
            ("dl", 1.875, -46.0, math.pi / 2, 6.0),  # follower, 6 m behind
            ("dl", 1.875, -30.0, math.pi / 2, 4.0),
        ],
    )  # leader, 10 m ahead
    both = build_situation(ctx, ego, veh, {"ns": "green"}, arrays, 0)
    np.testing.assert_allclose(both.others[0, :2], [1.875, -46.0])  # nearest first: the follower
    leaders = build_situation(lead_ctx, ego, veh, {"ns": "green"}, arrays, 0)
    np.testing.assert_allclose(leaders.others[0, :2], [1.875, -30.0])
    np.testing.assert_allclose(leaders.others[1, :2], lead_ctx.slots.placeholder_xy[1])


def test_queue_ahead_counts_own_route_vehicles_ahead_until_they_leave_the_junction(crossroad):
    ctx, _ = _ctx(crossroad)
    ego = np.array([1.875, -60.0, 0.0, 0.0, math.pi / 2, 0.0])
    veh = _vehicles(
        crossroad,
        [
            ("dl", 1.875, -53.0, math.pi / 2, 0.0),  # queued ahead in the lane
            ("dl", 1.875, -30.0, math.pi / 2, 0.0),  # at the stop line
            ("dl", -5.0, 5.0, math.pi, 2.0),  # waiting in the box, turned half-way
            ("dl", -40.0, 5.6, math.pi, 8.0),  # out on the west arm: gone
            ("dl", 1.875, -70.0, math.pi / 2, 0.0),  # behind the ego
            ("du", 5.625, -40.0, math.pi / 2, 0.0),  # next lane, another route
            ("ud", -5.625, 10.0, -math.pi / 2, 8.0),
        ],
    )  # oncoming
    assert queue_ahead(ctx, ego, veh) == 3
    assert queue_ahead(ctx, ego, VehicleArrays.empty()) == 0


# ----------------------------------------------------------------------------- giving way (yield wall)


def _at_path(arrays, s_arc, speed=0.0):
    """Ego state on candidate path 0 at arc length ``s_arc`` [m]."""
    n = int(arrays.n_points[0])
    i = int(np.searchsorted(arrays.s[0, :n], s_arc))
    return np.array([arrays.xy[0, i, 0], arrays.xy[0, i, 1], speed, 0.0, arrays.heading[0, i], 0.0])


def test_time_to_cover_hand_values():
    from idc_control.right_of_way import time_to_cover

    assert time_to_cover(0.0, 3.0, 1.0, 8.0) == 0.0
    assert time_to_cover(8.0, 0.0, 1.0, 8.0) == pytest.approx(4.0)  # 8 = a t^2 / 2
    assert time_to_cover(40.0, 0.0, 2.0, 8.0) == pytest.approx(4.0 + 24.0 / 8.0)  # 16 m accelerating, 24 m at 8
    assert time_to_cover(10.0, 5.0, 0.0, 8.0) == pytest.approx(2.0)
    assert time_to_cover(10.0, 0.0, 0.0, 8.0) == math.inf


def test_yield_zone_of_the_left_turn(crossroad):
    from idc_control.right_of_way import yield_zones

    ctx, arrays = _ctx(crossroad)
    (z,) = yield_zones(ctx, arrays)
    assert z.route_index == crossroad.routes["ud"].index and z.signal_group == "ns"
    assert z.s_in < z.s_out
    stop = _at_path(arrays, z.s_in)
    # the ego's centre stops outside the strip around the oncoming lane's centreline (x = -5.625), inside the box
    assert abs(stop[0] + 5.625) >= ctx.settings.yield_clearance_m - 0.5
    assert -25.0 < stop[1] < 0.0
    assert yield_zones(*_ctx(crossroad, "straight")) == []


@pytest.mark.parametrize(
    "case, wall",
    [
        ("oncoming close", True),
        ("oncoming far", False),
        ("oncoming passed", False),
        ("oncoming waits at red", False),
        ("no traffic", False),
    ],
)
def test_yield_wall_gap_acceptance(crossroad, case, wall):
    ctx, arrays = _ctx(crossroad)
    (z,) = yield_zones(ctx, arrays)
    ego = _at_path(arrays, z.s_in - 8.0, 0.0)  # waiting in the box, 8 m before the strip
    rows, light = {
        "oncoming close": ([("ud", -5.625, 10.0, -math.pi / 2, 8.0)], "green"),  # 15 m to the strip
        "oncoming far": ([("ud", -5.625, 60.0, -math.pi / 2, 8.0)], "green"),  # 8 s away
        "oncoming passed": ([("ud", -5.625, -15.0, -math.pi / 2, 8.0)], "green"),
        "oncoming waits at red": ([("ud", -5.625, 27.4, -math.pi / 2, 0.0)], "red"),
        "no traffic": ([], "green"),
    }[case]
    sit = build_situation(ctx, ego, _vehicles(crossroad, rows), {"ns": light}, arrays, 0)
    if wall:  # the nearest slot of the ego's own route (dl): a stopped leader
        np.testing.assert_allclose(sit.others[0], z.wall)
        assert sit.others[0, 2] == 0.0
    assert not _has_wall(sit, z) if not wall else _has_wall(sit, z)


def _has_wall(sit, z):
    return bool(np.all(np.isclose(sit.others, z.wall), axis=-1).any())


def test_yield_wall_takes_its_place_among_the_own_route_leaders(crossroad):
    ctx, arrays = _ctx(crossroad)
    (z,) = yield_zones(ctx, arrays)
    ego = _at_path(arrays, z.s_in - 20.0, 0.0)
    threat = ("ud", -5.625, 10.0, -math.pi / 2, 8.0)
    near_leader = ("dl", *_at_path(arrays, z.s_in - 12.0)[[0, 1, 4]], 0.0)  # 8 m ahead: nearer than the wall
    far_leader = ("dl", *_at_path(arrays, z.s_in + 14.0)[[0, 1, 4]], 0.0)  # beyond the wall
    lights = {"ns": "green"}
    sit = build_situation(ctx, ego, _vehicles(crossroad, [threat, near_leader]), lights, arrays, 0)
    np.testing.assert_allclose(sit.others[0, :2], near_leader[1:3])
    np.testing.assert_allclose(sit.others[1], z.wall)
    sit = build_situation(ctx, ego, _vehicles(crossroad, [threat, far_leader]), lights, arrays, 0)
    np.testing.assert_allclose(sit.others[0], z.wall)
    np.testing.assert_allclose(sit.others[1, :2], far_leader[1:3])


def test_yield_wall_not_shown_to_a_committed_ego(crossroad):
    ctx, arrays = _ctx(crossroad)
    (z,) = yield_zones(ctx, arrays)
    threat = _vehicles(crossroad, [("ud", -5.625, 10.0, -math.pi / 2, 8.0)])
    lights = {"ns": "green"}
    for ego in (
        _at_path(arrays, z.s_in + 1.5, 2.0),  # centre in the strip
        _at_path(arrays, z.s_in - 4.0, 6.0),  # 6 m/s needs 6 m to stop at 3 m/s^2: cannot stop before it
        _at_path(arrays, z.s_in - 45.0, 8.0),
    ):  # far upstream (beyond yield_view_m)
        assert not _has_wall(build_situation(ctx, ego, threat, lights, arrays, 0), z)
    assert _has_wall(build_situation(ctx, _at_path(arrays, z.s_in - 8.0), threat, lights, arrays, 0), z)
    # an ego the wall has held creeps up to the strip's edge (the shield's tolerance): it can still stop, so it
    # is not committed, and the wall stays while the oncoming car is near (else it would drive into its path)
    for creeping in (_at_path(arrays, z.s_in - 0.05, 0.5), _at_path(arrays, z.s_in + 0.1, 0.3)):
        assert _has_wall(build_situation(ctx, creeping, threat, lights, arrays, 0), z)
    ctx_off = TaskContext(crossroad, "left", EncoderSettings(yield_wall=False))
    assert not _has_wall(build_situation(ctx_off, _at_path(arrays, z.s_in - 8.0), threat, lights, arrays, 0), z)


def test_tensor_cache_survives_a_reused_id():
    """A cached tensor belongs to its array, not to an id a freed array leaves behind."""
    from idc_control.encoder import _TENSORS, _as_tensor

    like = torch.zeros(1)
    a = np.arange(3.0)
    assert _as_tensor(a, like).tolist() == [0.0, 1.0, 2.0]
    key = (id(a), like.dtype, like.device)
    b = np.arange(52.0)
    _TENSORS[(id(b), like.dtype, like.device)] = _TENSORS.pop(key)  # as if b had been given a's id
    assert _as_tensor(b, like).shape == (52,)


@pytest.mark.parametrize(
    "gap_m, decel, doomed",
    [
        (7.5, 0.0, False),  # a leader that keeps its speed: the ego only has to hold its own
        (7.5, None, True),  # the same leader braking at the traffic's 4.5 m/s^2: 3 m/s^2 of ego braking is too little
        (20.0, None, False),  # far enough behind even a braking leader
    ],
)
def test_a_start_behind_a_leader_that_may_brake_is_doomed(crossroad, gap_m, decel, doomed):
    from idc_control.outcome import unavoidable_ahead

    ctx = TaskContext(crossroad, "straight")
    ego = np.array([5.625, -60.0, 8.0, 0.0, math.pi / 2, 0.0])
    ahead = VehicleArrays(
        np.array([5.625]),
        np.array([-60.0 + gap_m]),
        np.array([math.pi / 2]),
        np.array([8.0]),
        np.array([crossroad.routes["du"].index]),
    )
    hit = unavoidable_ahead(ego, ahead, ctx, leader_decel_mps2=decel)
    assert (len(hit) == 1) == doomed


@pytest.mark.parametrize(
    "gap_m, ego_speed, doomed",
    [
        (8.0, 0.6, True),  # a slow ego placed 8 m ahead of a car at 6 m/s: 4 m of braking at 4.5 m/s^2 is too much
        (8.0, 6.0, False),  # the same gap at the follower's speed
        (20.0, 0.6, False),  # far enough ahead for it to stop
    ],
)
def test_a_start_just_ahead_of_a_faster_follower_is_doomed(crossroad, gap_m, ego_speed, doomed):
    from idc_control.outcome import unavoidable_behind

    ctx = TaskContext(crossroad, "right")
    ego = np.array([9.375, -40.0, ego_speed, 0.0, math.pi / 2, 0.0])
    behind = VehicleArrays(
        np.array([9.375, 5.625]),
        np.array([-40.0 - gap_m, -40.0 - gap_m]),
        np.full(2, math.pi / 2),
        np.array([6.0, 6.0]),
        np.array([crossroad.routes["dr"].index, crossroad.routes["du"].index]),
    )
    hit = unavoidable_behind(ego, behind, ctx)
    assert hit.tolist() == ([0] if doomed else [])  # the car in the next lane (index 1) never counts


def test_yield_barrier_is_every_candidate_wall_and_a_chain_in_the_priority_lane(crossroad):
    from idc_control.right_of_way import YIELD_CHAIN_OFFSET_M, YIELD_CHAIN_SPAN_M, yield_barrier, yield_zones

    ctx, arrays = _ctx(crossroad)
    k = int(arrays.xy.shape[0])
    zones = [z for j in range(k) for z in yield_zones(ctx, arrays, j)]
    assert len(zones) == k  # every left-turn candidate crosses the oncoming lane
    barrier = yield_barrier(ctx, arrays, zones[0].route_index)
    walls, chain = barrier[:k], barrier[k:]
    np.testing.assert_allclose(walls, np.array([z.wall for z in zones]))
    # the chain stands in the oncoming lane (x = -5.625, southbound), offset towards the ego's side (east)
    np.testing.assert_allclose(chain[:, 0], -5.625 + YIELD_CHAIN_OFFSET_M, atol=1e-9)
    np.testing.assert_allclose(chain[:, 2:], np.tile([0.0, -math.pi / 2], (len(chain), 1)), atol=1e-12)
    # circles evenly 2 * 1.4 m apart: no gap an ego circle could pass through
    circles_y = np.unique(np.round(np.concatenate([chain[:, 1] - 1.4, chain[:, 1] + 1.4]), 6))
    np.testing.assert_allclose(np.diff(circles_y), 2.8, atol=1e-6)
    # it covers every candidate's crossing by the span either way (along the lane = -y from its stop line y = 25)
    crossings_y = [25.0 - z.cross_along for z in zones]
    assert chain[:, 1].max() >= max(crossings_y) + YIELD_CHAIN_SPAN_M - 5.6
    assert chain[:, 1].min() <= min(crossings_y) - YIELD_CHAIN_SPAN_M + 5.6


def test_yield_wall_measures_the_ego_on_its_nearest_candidate(crossroad):
    """An ego on the outer candidate is measured on that path, not projected onto path 0."""
    from idc_control.right_of_way import nearest_candidate

    ctx, arrays = _ctx(crossroad)
    k = int(arrays.xy.shape[0]) - 1
    n = int(arrays.n_points[k])
    i = n // 2
    ego = np.array([arrays.xy[k, i, 0], arrays.xy[k, i, 1], 3.0, 0.0, arrays.heading[k, i], 0.0])
    got_k, got_i = nearest_candidate(ego, arrays)
    assert got_k == k and abs(arrays.s[k, got_i] - arrays.s[k, i]) < 1e-9


def test_crossing_on_red_flags_runners_and_cars_in_the_box_against_their_light(crossroad):
    from idc_control.right_of_way import crossing_on_red

    ctx, _ = _ctx(crossroad)
    decel = crossroad.spec.traffic.vehicle.decel_mps2
    d_stop = 8.0**2 / (2.0 * decel)  # what a car at 8 m/s needs to stop
    veh = _vehicles(
        crossroad,
        [
            ("lr", -25.0 - d_stop + 1.0, -5.625, 0.0, 8.0),  # cannot stop before its line
            ("lr", -25.0 - d_stop - 1.0, -5.625, 0.0, 8.0),  # can: it will stop
            ("lr", -10.0, -5.625, 0.0, 3.0),  # in the box
            ("lr", 30.0, -5.625, 0.0, 8.0),  # out past its exit line: gone
            ("ud", -5.625, 30.0, -math.pi / 2, 8.0),
        ],
    )  # north-south has green
    lights = {"ns": "green", "ew": "red"}
    got = crossing_on_red(ctx, veh.x, veh.y, veh.speed, veh.route, lights)
    assert got.tolist() == [True, False, True, False, False]
    assert not crossing_on_red(ctx, veh.x, veh.y, veh.speed, veh.route, {"ns": "green", "ew": "green"}).any()
    # a missing light state counts as red; an unknown route is not flagged
    assert crossing_on_red(ctx, veh.x, veh.y, veh.speed, veh.route, {}).tolist() == [True, False, True, False, True]
    unknown = np.array([-1, -1, -1, -1, -1])
    assert not crossing_on_red(ctx, veh.x, veh.y, veh.speed, unknown, lights).any()


def test_nearest_candidate_from_the_caller_s_segments_agrees_with_the_search(crossroad):
    """Given each candidate's nearest point (the tracker's segment walk), the K points decide; the same answer
    as searching every point, without the search."""
    from idc_control.right_of_way import nearest_candidate

    ctx, arrays = _ctx(crossroad)
    rng = np.random.default_rng(3)
    for _ in range(50):
        k0 = int(rng.integers(arrays.xy.shape[0]))
        i = int(rng.integers(int(arrays.n_points[k0])))
        ego = np.array([*(arrays.xy[k0, i] + rng.normal(0.0, 0.3, 2)), 5.0, 0.0, 0.0, 0.0])
        segs = np.array(
            [
                int(np.argmin(((arrays.xy[k, : int(arrays.n_points[k])] - ego[:2]) ** 2).sum(-1)))
                for k in range(arrays.xy.shape[0])
            ]
        )
        assert nearest_candidate(ego, arrays, segs) == nearest_candidate(ego, arrays)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ego_st, st.lists(vehicle_st, max_size=40), st.floats(5.0, 60.0))
def test_compiled_shield_selection_equals_nearby_vehicles(ego, rows, radius):
    ctx = TaskContext(SC, "left", EncoderSettings())
    ego, v = np.array(ego), vehicle_arrays(rows)
    want, want_curv = nearby_vehicles(ctx, ego, v, radius)
    out, curv, src = np.empty((len(v), 4)), np.empty(len(v)), np.empty(len(v), dtype=np.int64)
    m = nearby_slots(
        ego,
        *vehicle_fields(v),
        ctx.route_curvature,
        radius,
        FOLLOWER_LATERAL_M,
        math.cos(FOLLOWER_CONE_RAD),
        out,
        curv,
        src,
    )
    np.testing.assert_array_equal(out[:m], want)
    fields = vehicle_fields(v)
    np.testing.assert_array_equal(np.stack([fields[0], fields[1], fields[2], fields[3]], -1)[src[:m]], want)
    np.testing.assert_array_equal(curv[:m], want_curv)
