"""The compiled tracker-side observation equals the training encoder (build_situation + encode), and the
compiled segment walk and shield vehicle selection equal theirs: hypothesis properties and recorded SUMO
states."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idc_control import observation_kernels as ok
from idc_control.situation import (
    FOLLOWER_CONE_RAD,
    FOLLOWER_LATERAL_M,
    EncoderSettings,
    Situation,
    TaskContext,
    VehicleArrays,
    build_situation,
    nearby_vehicles,
)
from idc_control.encoder import encode
from idc_control.inputs import clean_vehicles
from idc_planning.path import advance_segment, stack_paths
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))
PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LIGHTS = st.sampled_from([{}, {"ns": "red"}, {"ns": "yellow"}, {"ns": "green"}, {"ns": "off"}])


def _setup(task: str, leaders_only: bool = False, frame: str = "map"):
    ctx = TaskContext(SC, task, replace(EncoderSettings(), own_route_leaders_only=leaders_only, frame=frame))
    paths = pregenerated_paths(SC, task)
    arrays = stack_paths(paths)
    return ctx, paths, arrays, ok.CandidateObserver(ctx, arrays)


SETUPS = {(t, lo, "map"): _setup(t, lo) for t in ("left", "straight", "right") for lo in (False, True)}
SETUPS.update({(t, False, "ego"): _setup(t, False, "ego") for t in ("left", "straight", "right")})


def reference_observation(ctx: TaskContext, arrays, ego, vehicles, lights, seg):
    """What the tracker computed before: build_situation on path 0, tiled over the candidates, encode."""
    k = arrays.table.shape[0]
    base = build_situation(ctx, ego, vehicles, lights, arrays, 0, int(seg[0]), segments=seg)
    sit = Situation(
        np.tile(ego, (k, 1)), np.tile(base.others, (k, 1, 1)), np.tile(base.curvature, (k, 1)), np.arange(k), seg
    )
    return encode(ctx, sit, arrays), base


def assert_observation_equal(setup, ego, vehicles, lights, seg):
    ctx, _, arrays, observer = setup
    ref, base = reference_observation(ctx, arrays, ego, vehicles, lights, seg)
    got = observer(ego, ok.vehicle_fields(vehicles), lights, seg)
    np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(observer.slots, base.others, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(observer.curvature, base.curvature)


ego_st = st.tuples(
    st.floats(-30, 30),
    st.floats(-60, 30),
    st.floats(-1.0, 15.0),
    st.floats(-1.0, 1.0),
    st.floats(-math.pi, math.pi),
    st.floats(-1.0, 1.0),
)
vehicle_st = st.tuples(
    st.floats(-80, 80),
    st.floats(-80, 80),
    st.floats(-math.pi, math.pi),
    st.floats(0, 15),
    st.integers(-2, len(SC.routes) + 1),
)


def _vehicles(rows, duplicate_distance: bool = False) -> VehicleArrays:
    if not rows:
        return VehicleArrays.empty()
    a = np.array([r[:4] for r in rows], dtype=float)
    if duplicate_distance and len(rows) > 1:  # same place twice: the tie goes to the first, as a stable sort
        a[1, :2] = a[0, :2]
    return VehicleArrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], np.array([r[4] for r in rows], dtype=np.int64))


def _segments(paths, ego):
    return np.array([int(p.nearest_segment(np.asarray(ego[:2])[None])[0]) for p in paths], dtype=np.int64)


@PROPS
@given(
    st.sampled_from(sorted(SETUPS)),
    ego_st,
    st.lists(vehicle_st, max_size=40),
    LIGHTS,
    st.booleans(),
    st.integers(-30, 30),
)
def test_compiled_observation_equals_the_training_encoder(key, ego, rows, lights, tie, seg_shift):
    setup = SETUPS[key]
    ego = np.array(ego)
    n_seg = setup[2].table.shape[1]
    seg = np.clip(_segments(setup[1], ego) + seg_shift, 0, n_seg - 1)  # also off the nearest segment
    assert_observation_equal(setup, ego, _vehicles(rows, tie), lights, seg)


def test_the_vehicles_of_an_interested_group_fill_its_slots_nearest_first():
    setup = SETUPS[("left", False, "map")]
    ctx = setup[0]
    ud = SC.routes["ud"].index
    rows = [(-5.625, y, -math.pi / 2, 6.0, ud) for y in (30.0, 5.0, 10.0, 20.0, 90.0)]  # 90 m: not relevant
    ego = np.array([1.875, -40.0, 5.0, 0.0, math.pi / 2, 0.0])
    assert_observation_equal(setup, ego, _vehicles(rows), {"ns": "red"}, _segments(setup[1], ego))
    first = ctx.slots.route.index("ud")
    np.testing.assert_allclose(setup[3].slots[first : first + 2, 1], [5.0, 10.0])


@PROPS
@given(st.sampled_from(["left", "straight", "right"]), ego_st, st.integers(-60, 60))
def test_compiled_segment_walk_equals_advance_segment(task, ego, back):
    _, paths, arrays, _ = SETUPS[(task, False, "map")]
    k, n_seg = arrays.table.shape[:2]
    start = np.clip(_segments(paths, ego) + back, 0, n_seg - 1)
    want = advance_segment(np.tile(ego[:2], (k, 1)), start, arrays, np.arange(k), iterations=2, max_step=400)
    got = start.copy()
    ok.advance_segments(ego[0], ego[1], got, arrays.table, 2, 400)
    np.testing.assert_array_equal(got, want)


@PROPS
@given(ego_st, st.lists(vehicle_st, max_size=40), st.floats(5.0, 60.0))
def test_compiled_shield_selection_equals_nearby_vehicles(ego, rows, radius):
    ctx = SETUPS[("left", False, "map")][0]
    ego, v = np.array(ego), _vehicles(rows)
    want, want_curv = nearby_vehicles(ctx, ego, v, radius)
    out, curv, src = np.empty((len(v), 4)), np.empty(len(v)), np.empty(len(v), dtype=np.int64)
    m = ok.nearby_slots(
        ego,
        *ok.vehicle_fields(v),
        ctx.route_curvature,
        radius,
        FOLLOWER_LATERAL_M,
        math.cos(FOLLOWER_CONE_RAD),
        out,
        curv,
        src,
    )
    np.testing.assert_array_equal(out[:m], want)
    fields = ok.vehicle_fields(v)
    np.testing.assert_array_equal(np.stack([fields[0], fields[1], fields[2], fields[3]], -1)[src[:m]], want)
    np.testing.assert_array_equal(curv[:m], want_curv)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0.0, 1e4, -3e3, math.nan, math.inf, 5.0]), st.integers(0, 3)), max_size=6))
def test_compiled_validity_check_agrees_with_the_input_rules(bad):
    """The allocation-free fast path says "valid" exactly when no input rule of idc_control.inputs applies."""
    n = 6
    f = [np.full(n, 1.0) for _ in range(4)]  # x, y, speed, heading
    for value, field in bad:
        f[field][len(bad) % n] = value
    v = VehicleArrays(f[0], f[1], f[3], f[2], np.zeros(n, dtype=np.int64))
    counts: dict = {}
    clean_vehicles(v, 0.0, 2000.0, 4, counts)
    assert ok.all_valid(*ok.vehicle_fields(v), 4, 2000.0) == (not counts)


@pytest.mark.slow
def test_compiled_observation_equals_the_encoder_on_recorded_sumo_states():
    """300 cycles of the shipped left-turn tracker driving through SUMO traffic (as the bench records)."""
    pytest.importorskip("libsumo")
    from idc_control.bench import record_states
    from idc_control.tracker import load_tracker
    from idc_planning.resources import config_dir

    tracker = load_tracker(config_dir() / "models" / "left.pt", SC, "left")
    tracker.set_candidates(pregenerated_paths(SC, "left"))
    states = record_states(tracker, 300, seed=3, progress=False)
    setup = (tracker.ctx, tracker.paths, tracker.arrays, ok.CandidateObserver(tracker.ctx, tracker.arrays))
    n_vehicles = 0
    for ego, vehicles, lights in states:
        n_vehicles += len(vehicles)
        assert_observation_equal(setup, ego, vehicles, lights, _segments(tracker.paths, ego))
    assert n_vehicles > 300 * 20  # real traffic, not empty roads


@pytest.mark.parametrize("frame", ["map", "ego"])
def test_compiled_observation_shows_the_yield_wall_like_the_encoder(frame):
    """The left turn waiting in the box with oncoming traffic close: the wall is among the own-route slots of
    both, and the observer keeps it for the shield (``observer.wall``)."""
    from idc_control.right_of_way import yield_zones

    setup = SETUPS[("left", False, frame)]
    ctx, paths, arrays, observer = setup
    (z,) = yield_zones(ctx, arrays)
    n = int(arrays.n_points[0])
    i = int(np.searchsorted(arrays.s[0, :n], z.s_in - 8.0))
    ego = np.array([arrays.xy[0, i, 0], arrays.xy[0, i, 1], 0.0, 0.0, arrays.heading[0, i], 0.0])
    threat = VehicleArrays(
        np.array([-5.625]),
        np.array([10.0]),
        np.array([-math.pi / 2]),
        np.array([8.0]),
        np.array([SC.routes["ud"].index], dtype=np.int64),
    )
    assert_observation_equal(setup, ego, threat, {"ns": "green"}, _segments(paths, ego))
    np.testing.assert_allclose(observer.wall, z.wall)
    np.testing.assert_allclose(observer.slots[0], z.wall)
    observer(ego, ok.vehicle_fields(VehicleArrays.empty()), {"ns": "green"}, _segments(paths, ego))
    assert observer.wall is None
