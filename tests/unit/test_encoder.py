"""The compiled tracker-side observation (``CandidateObserver``) equals the training encoder (build_situation +
encode), and the compiled segment walk equals ``advance_segment``: hypothesis properties and recorded SUMO states."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idc_control.situation import (
    EncoderSettings,
    Situation,
    TaskContext,
    VehicleArrays,
    build_situation,
    vehicle_fields,
)
from idc_control.encoder import CandidateObserver, advance_segments, encode
from idc_planning.path import advance_segment, stack_paths
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from traffic_strategies import ego_st, vehicle_arrays, vehicle_st

SC = load_scenario(resolve_config("crossroad"))
PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LIGHTS = st.sampled_from([{}, {"ns": "red"}, {"ns": "yellow"}, {"ns": "green"}, {"ns": "off"}])


def _setup(task: str, leaders_only: bool = False, frame: str = "map"):
    ctx = TaskContext(SC, task, replace(EncoderSettings(), own_route_leaders_only=leaders_only, frame=frame))
    paths = pregenerated_paths(SC, task)
    arrays = stack_paths(paths)
    return ctx, paths, arrays, CandidateObserver(ctx, arrays)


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
    got = observer(ego, vehicle_fields(vehicles), lights, seg)
    np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(observer.slots, base.others, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(observer.curvature, base.curvature)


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
    assert_observation_equal(setup, ego, vehicle_arrays(rows, tie), lights, seg)


def test_the_vehicles_of_an_interested_group_fill_its_slots_nearest_first():
    setup = SETUPS[("left", False, "map")]
    ctx = setup[0]
    ud = SC.routes["ud"].index
    rows = [(-5.625, y, -math.pi / 2, 6.0, ud) for y in (30.0, 5.0, 10.0, 20.0, 90.0)]  # 90 m: not relevant
    ego = np.array([1.875, -40.0, 5.0, 0.0, math.pi / 2, 0.0])
    assert_observation_equal(setup, ego, vehicle_arrays(rows), {"ns": "red"}, _segments(setup[1], ego))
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
    advance_segments(ego[0], ego[1], got, arrays.table, 2, 400)
    np.testing.assert_array_equal(got, want)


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
    setup = (tracker.ctx, tracker.paths, tracker.arrays, CandidateObserver(tracker.ctx, tracker.arrays))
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
    observer(ego, vehicle_fields(VehicleArrays.empty()), {"ns": "green"}, _segments(paths, ego))
    assert observer.wall is None
