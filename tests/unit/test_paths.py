"""Candidate paths (seed paper Algorithm 1) of every task of both shipped scenarios.

Geometry contract: straight lead-in on the entry lane centreline through the stop-line point, cubic Bezier
through the junction, straight lead-out on each exit lane's centreline with that lane's heading; tangent
continuous, drivable (front-wheel angle and lateral acceleration), equally spaced points.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from conftest import SCENARIO_NAMES
from idc_planning.path import Path
from idc_planning.planner import (
    PlannerSettings,
    SpeedProfile,
    bezier,
    candidate_id,
    plan,
    pregenerated_paths,
    ramped_speed_limit,
    realtime_paths,
)
from idc_planning.scenario import wrap_angle

# Vehicle limits (paper Table I): max front-wheel angle 0.4 rad, wheelbase L_f + L_r = 1.19 + 1.46 m.
MAX_FRONT_WHEEL_RAD = 0.4
WHEELBASE_M = 1.19 + 1.46
KAPPA_MAX = math.tan(MAX_FRONT_WHEEL_RAD) / WHEELBASE_M  # ~0.1595 1/m
MAX_LAT_ACCEL = 0.9 * 9.81  # friction 0.9 [m/s^2]


#: how far a polyline with this spacing may pass from a point of the curve it samples (chord sagitta)
def sagitta(spacing: float) -> float:
    return KAPPA_MAX * spacing**2 / 8.0 + 1e-9


CASES = [(sc, task) for sc in SCENARIO_NAMES for task in ("left", "straight", "right")]


def left_normal(direction):
    return np.array([-direction[1], direction[0]])


def lane_frame(lane, xy):
    """(along, lateral) of points relative to the lane's centreline (origin at lane.start)."""
    rel = np.asarray(xy) - lane.start
    return rel @ lane.direction, rel @ left_normal(lane.direction)


def menger_curvature(xy):
    """Signed curvature of every interior point from its two neighbours (geometry only, no headings)."""
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    ab, bc, ac = b - a, c - b, c - a
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    return 2.0 * cross / (np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ac, axis=1))


@pytest.fixture(scope="module")
def paths_of(scenarios):
    cache = {}

    def get(name, task, settings=PlannerSettings()):
        key = (name, task, settings)
        if key not in cache:
            cache[key] = pregenerated_paths(scenarios[name], task, settings)
        return cache[key]

    return get


@pytest.mark.parametrize("name, task", CASES)
def test_one_candidate_per_exit_lane(scenarios, paths_of, name, task):
    spec = scenarios[name].task(task)
    paths = paths_of(name, task)
    assert [p.id for p in paths] == [candidate_id(task, ex) for ex in spec.exit_lanes]
    assert [p.id for p in paths] == [f"{task}:{ex}" for ex in spec.exit_lanes]
    assert len({p.id for p in paths}) == len(paths)


@pytest.mark.parametrize("name, task", CASES)
def test_lead_in_on_entry_centreline_through_stop_line(scenarios, paths_of, name, task):
    sc = scenarios[name]
    settings = PlannerSettings()
    entry = sc.lanes[sc.task(task).entry_lane]
    for p in paths_of(name, task):
        # starts lead_in_m before the stop line, on the centreline, inside the lane
        np.testing.assert_allclose(p.xy[0], entry.end - settings.lead_in_m * entry.direction, atol=1e-9)
        assert abs(wrap_angle(p.heading[0] - entry.heading)) < 1e-9
        along, lateral = lane_frame(entry, p.xy[0])
        assert 0.0 <= along <= entry.length_m
        # every lead-in point lies on the centreline with the lane heading
        lead = p.s < settings.lead_in_m - 1e-9
        assert lead.sum() >= int(settings.lead_in_m / settings.point_spacing_m) - 1
        _, lat = lane_frame(entry, p.xy[lead])
        np.testing.assert_allclose(lat, 0.0, atol=1e-9)
        np.testing.assert_allclose(wrap_angle(p.heading[lead] - entry.heading), 0.0, atol=1e-9)
        # the path passes through the stop-line point, at arc length lead_in_m
        q = p.query(entry.end)
        assert np.linalg.norm(q.foot - entry.end) < sagitta(settings.point_spacing_m)
        assert abs(q.lateral_error) < sagitta(settings.point_spacing_m)
        assert q.s == pytest.approx(settings.lead_in_m, abs=1e-3)
        assert abs(wrap_angle(q.heading - entry.heading)) < KAPPA_MAX * settings.point_spacing_m


@pytest.mark.parametrize("name, task", CASES)
def test_lead_out_on_exit_centreline_with_lane_heading(scenarios, paths_of, name, task):
    sc = scenarios[name]
    settings = PlannerSettings()
    spec = sc.task(task)
    for p, exit_id in zip(paths_of(name, task), spec.exit_lanes):
        lane = sc.lanes[exit_id]
        assert not lane.inbound
        # end point: on the centreline, lead_out_m beyond the exit line, with the lane's heading
        along, lateral = lane_frame(lane, p.xy[-1])
        assert abs(lateral) < 1e-9
        assert along == pytest.approx(settings.lead_out_m, abs=settings.point_spacing_m)
        assert abs(wrap_angle(p.heading[-1] - lane.heading)) < 1e-6
        # the whole lead-out: centreline, lane heading; it starts at the exit-line point
        q = p.query(lane.start)
        assert np.linalg.norm(q.foot - lane.start) < sagitta(settings.point_spacing_m)
        assert abs(q.lateral_error) < sagitta(settings.point_spacing_m)
        out = p.s > q.s + 1e-9
        assert out.sum() >= int(settings.lead_out_m / settings.point_spacing_m) - 1
        a, lat = lane_frame(lane, p.xy[out])
        np.testing.assert_allclose(lat, 0.0, atol=1e-9)
        assert (a > 0).all()
        np.testing.assert_allclose(wrap_angle(p.heading[out] - lane.heading), 0.0, atol=1e-6)
        # the Bezier part stays inside the junction box
        mid = (p.s > settings.lead_in_m + 1e-6) & (p.s < q.s - 1e-6)
        assert sc.in_junction(p.xy[mid]).all()


@pytest.mark.parametrize("name, task", CASES)
def test_tangent_continuity(scenarios, paths_of, name, task):
    sc = scenarios[name]
    settings = PlannerSettings()
    spec = sc.task(task)
    entry = sc.lanes[spec.entry_lane]
    step_max = KAPPA_MAX * settings.point_spacing_m + 1e-9
    for p, exit_id in zip(paths_of(name, task), spec.exit_lanes):
        dh = np.diff(p.heading_unwrapped)
        assert np.abs(dh).max() <= step_max, p.id
        # the heading is the geometry's tangent: chord directions lie between the neighbouring headings
        chord = np.arctan2(p.seg_dir[:, 1], p.seg_dir[:, 0])
        mid = p.heading_unwrapped[:-1] + 0.5 * dh
        assert np.abs(wrap_angle(chord - mid)).max() <= 0.5 * step_max, p.id
        # no kink at the two junctions: chords on both sides of each junction point agree
        for point in (entry.end, sc.lanes[exit_id].start):
            k = int(np.argmin(np.linalg.norm(p.xy - point, axis=1)))
            jump = wrap_angle(chord[k] - chord[k - 1])
            assert abs(jump) <= step_max, (p.id, k, jump)
            assert abs(wrap_angle(p.heading[k] - chord[k - 1])) <= step_max
            assert abs(wrap_angle(p.heading[k] - chord[k])) <= step_max


@pytest.mark.parametrize("name, task", CASES)
def test_curvature_is_drivable(paths_of, name, task):
    for p in paths_of(name, task):
        kappa = p.curvature
        geom = menger_curvature(p.xy)
        assert np.abs(kappa).max() <= KAPPA_MAX, p.id
        assert np.abs(geom).max() <= KAPPA_MAX, p.id
        assert (np.abs(kappa) * p.speed**2).max() <= MAX_LAT_ACCEL, p.id
        assert (np.abs(geom) * p.speed[1:-1] ** 2).max() <= MAX_LAT_ACCEL, p.id
        # the sign of the turn: left turns have positive curvature, right turns negative
        total_turn = p.heading_unwrapped[-1] - p.heading_unwrapped[0]
        expected = {"left": math.pi / 2, "straight": 0.0, "right": -math.pi / 2}[task]
        assert total_turn == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("name, task", CASES)
@pytest.mark.parametrize("spacing", [0.1, 0.5])
def test_points_equally_spaced(paths_of, name, task, spacing):
    settings = PlannerSettings(point_spacing_m=spacing)
    for p in paths_of(name, task, settings):
        mean = float(np.mean(p.seg_len))
        assert mean == pytest.approx(spacing, rel=0.5 / (p.n - 1) + 1e-9)
        # chords equal the arc length they span; a chord over a curved stretch is shorter by at most
        # kappa^2 ds^3 / 24
        assert np.abs(p.seg_len - mean).max() <= KAPPA_MAX**2 * spacing**3 / 24 + 1e-6 * spacing


def test_lead_lengths_follow_settings(crossroad):
    short = PlannerSettings(lead_in_m=10.0, lead_out_m=5.0)
    entry = crossroad.lanes["south_in_0"]
    for p, ex in zip(pregenerated_paths(crossroad, "left", short), crossroad.task("left").exit_lanes):
        np.testing.assert_allclose(p.xy[0], entry.end - 10.0 * entry.direction, atol=1e-9)
        along, _ = lane_frame(crossroad.lanes[ex], p.xy[-1])
        assert along == pytest.approx(5.0, abs=0.1)
    none = pregenerated_paths(crossroad, "left", PlannerSettings(lead_in_m=0.0, lead_out_m=0.0))
    for p, ex in zip(none, crossroad.task("left").exit_lanes):
        np.testing.assert_allclose(p.xy[0], entry.end, atol=1e-9)
        np.testing.assert_allclose(p.xy[-1], crossroad.lanes[ex].start, atol=1e-9)


def test_bezier_derivatives():
    control = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 3.0], [4.0, 0.0]])
    t = np.linspace(0.0, 1.0, 11)
    pts, d1, d2 = bezier(control, t)
    np.testing.assert_allclose(pts[0], control[0])
    np.testing.assert_allclose(pts[-1], control[3])
    np.testing.assert_allclose(d1[0], 3 * (control[1] - control[0]))
    np.testing.assert_allclose(d1[-1], 3 * (control[3] - control[2]))
    h = 1e-6
    for f, df in ((lambda tt: bezier(control, tt)[0], d1), (lambda tt: bezier(control, tt)[1], d2)):
        num = (f(np.clip(t + h, 0, 1)) - f(np.clip(t - h, 0, 1))) / (np.clip(t + h, 0, 1) - np.clip(t - h, 0, 1))[
            :, None
        ]
        np.testing.assert_allclose(num, df, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------- realtime mode


def ego_poses(sc, task):
    """Ego poses along the task: upstream on the lane (offset, rotated), at the stop line, in the junction."""
    entry = sc.lanes[sc.task(task).entry_lane]
    n = left_normal(entry.direction)
    poses = []
    for back, offset, dyaw in ((30.0, 0.0, 0.0), (12.0, 0.6, 0.08), (3.0, -0.5, -0.1), (0.0, 0.0, 0.0)):
        xy = entry.end - back * entry.direction + offset * n
        poses.append((float(xy[0]), float(xy[1]), entry.heading + dyaw))
    # a few metres into the junction, on the pregenerated path of the first candidate
    p = pregenerated_paths(sc, task)[0]
    xy, heading, _ = p.at_arc_length(PlannerSettings().lead_in_m + 6.0)
    poses.append((float(xy[0]), float(xy[1]), float(heading)))
    return poses


@pytest.mark.parametrize("name, task", CASES)
def test_realtime_paths_start_at_ego_and_end_on_exit_lanes(scenarios, name, task):
    sc = scenarios[name]
    settings = PlannerSettings(mode="realtime")
    spec = sc.task(task)
    for x, y, yaw in ego_poses(sc, task):
        paths = realtime_paths(sc, task, x, y, yaw, settings)
        assert [p.id for p in paths] == [candidate_id(task, ex) for ex in spec.exit_lanes]
        assert plan(sc, task, settings, (x, y, yaw))[0].xy.tobytes() == paths[0].xy.tobytes()
        for p, exit_id in zip(paths, spec.exit_lanes):
            lane = sc.lanes[exit_id]
            np.testing.assert_allclose(p.xy[0], [x, y], atol=1e-12)
            assert abs(wrap_angle(p.heading[0] - yaw)) < 1e-9
            assert abs(wrap_angle(math.atan2(p.seg_dir[0, 1], p.seg_dir[0, 0]) - yaw)) < 0.05
            along, lateral = lane_frame(lane, p.xy[-1])
            assert abs(lateral) < 1e-9
            assert along == pytest.approx(settings.lead_out_m, abs=settings.point_spacing_m)
            assert abs(wrap_angle(p.heading[-1] - lane.heading)) < 1e-6
            q = p.query(lane.start)
            assert np.linalg.norm(q.foot - lane.start) < sagitta(settings.point_spacing_m)
            assert np.abs(np.diff(p.heading_unwrapped)).max() < 0.1  # no kinks anywhere
            assert np.abs(p.seg_len - p.seg_len.mean()).max() <= 1e-3 * settings.point_spacing_m


def test_realtime_heading_is_wrapped_and_needs_a_pose(crossroad):
    entry = crossroad.lanes["south_in_0"]
    x, y = entry.end - 10.0 * entry.direction
    a = realtime_paths(crossroad, "left", x, y, entry.heading)
    b = realtime_paths(crossroad, "left", x, y, entry.heading + 2 * math.pi)  # same pose, other yaw branch
    for pa, pb in zip(a, b):
        np.testing.assert_allclose(pa.xy, pb.xy, atol=1e-9)
        assert (pa.heading > -math.pi).all() and (pa.heading <= math.pi).all()
    with pytest.raises(ValueError, match="ego pose"):
        plan(crossroad, "left", PlannerSettings(mode="realtime"))


@pytest.mark.parametrize("name, task", [("crossroad", "left"), ("crossroad", "right"), ("testroad", "right")])
def test_realtime_path_of_a_centred_ego_keeps_its_lane_and_is_drivable(scenarios, name, task):
    """An ego on its entry lane centreline, aligned, 30 m before the stop line: the realtime candidates must
    stay on the entry lane up to the stop line (planner docstring: "follows the ego's lane up to the
    junction and turns from there") and be drivable, like the pregenerated ones."""
    sc = scenarios[name]
    entry = sc.lanes[sc.task(task).entry_lane]
    x, y = entry.end - 30.0 * entry.direction
    for p in realtime_paths(sc, task, x, y, entry.heading):
        along, lateral = lane_frame(entry, p.xy)
        before = along < entry.length_m
        assert np.abs(lateral[before]).max() < 0.25 * entry.width_m, p.id
        assert np.abs(p.curvature).max() <= KAPPA_MAX, p.id
        assert (np.abs(p.curvature) * p.speed**2).max() <= MAX_LAT_ACCEL, p.id


# ------------------------------------------------------------------------------------- speed profile


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_speed_per_region(scenarios, name):
    sc = scenarios[name]
    jx, jy = sc.spec.junction.x_range_m, sc.spec.junction.y_range_m

    def strictly(xy, margin):
        return (
            (xy[:, 0] > jx[0] + margin)
            & (xy[:, 0] < jx[1] - margin)
            & (xy[:, 1] > jy[0] + margin)
            & (xy[:, 1] < jy[1] - margin)
        )

    settings = PlannerSettings(speed=SpeedProfile(junction_mps=5.0, max_lateral_accel_mps2=None))
    for task in sc.task_names:
        for p in pregenerated_paths(sc, task, settings):
            inside = strictly(p.xy, 1e-6)
            outside = ~strictly(p.xy, -1e-6)
            assert inside.sum() > 100 and outside.sum() > 100
            np.testing.assert_array_equal(p.speed[inside], 5.0)
            np.testing.assert_array_equal(p.speed[outside], 8.0)
            # queries interpolate the expected speed: 5 m/s at the foot of a point in the box's middle
            k = int(np.argmax(inside))
            mid = p.xy[k + int(inside.sum()) // 2]
            assert p.expected_speed(mid + 0.3) == pytest.approx(5.0)
    # entry and exit overrides; default everywhere else
    sp = PlannerSettings(speed=SpeedProfile(default_mps=7.0, entry_mps=3.0, exit_mps=10.0, max_lateral_accel_mps2=None))
    p = pregenerated_paths(sc, "straight", sp)[0]
    entry = sc.lanes[sc.task("straight").entry_lane]
    along_entry, _ = lane_frame(entry, p.xy)
    assert set(np.unique(p.speed)) == {3.0, 7.0, 10.0}
    np.testing.assert_array_equal(p.speed[along_entry < entry.length_m - 1e-6], 3.0)
    np.testing.assert_array_equal(p.speed[strictly(p.xy, 1e-6)], 7.0)
    np.testing.assert_array_equal(p.speed[-int(30 / sp.point_spacing_m) :], 10.0)


@pytest.mark.parametrize("task", ["left", "straight", "right"])
def test_curves_limit_the_expected_speed(scenarios, task):
    """v^2 * curvature <= max_lateral_accel_mps2 along every candidate, reached with v dv/ds <= ramp_accel_mps2;
    where the path is straight the region speed stays."""
    sc, sp = scenarios["crossroad"], SpeedProfile()
    for p in pregenerated_paths(sc, task):
        h = np.unwrap(p.heading)
        curvature = np.abs(np.gradient(h, p.s))
        assert (p.speed**2 * curvature).max() <= sp.max_lateral_accel_mps2 * 1.02
        assert np.abs(np.diff(p.speed**2) / np.diff(p.s)).max() <= 2.0 * sp.ramp_accel_mps2 * 1.001
        assert p.speed[0] == p.speed[-1] == sp.default_mps
    slowest = min(p.speed.min() for p in pregenerated_paths(sc, task))
    expected = {"left": (6.0, 7.5), "straight": (8.0, 8.0), "right": (4.0, 5.5)}[task]  # 5.9 m/s^2 at 8 m/s
    assert expected[0] <= slowest <= expected[1]


def test_speed_profile_defaults():
    assert SpeedProfile().speeds() == (8.0, 8.0, 8.0)
    assert SpeedProfile(junction_mps=5.0).speeds() == (8.0, 5.0, 8.0)
    assert SpeedProfile(default_mps=6.0, entry_mps=0.0).speeds() == (0.0, 6.0, 6.0)


def test_path_rejects_bad_input():
    xy = np.stack([np.linspace(0, 1, 5), np.zeros(5)], axis=1)
    ok = Path("p", xy, np.zeros(5), np.ones(5))
    assert ok.length == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        Path("p", xy[:1], np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="heading and speed"):
        Path("p", xy, np.zeros(4), np.ones(5))
    with pytest.raises(ValueError, match="non-finite"):
        Path("p", xy, np.array([0, 0, np.nan, 0, 0]), np.ones(5))
    with pytest.raises(ValueError, match="repeated"):
        Path("p", np.concatenate([xy, xy[-1:]]), np.zeros(6), np.ones(6))
    with pytest.raises(ValueError):
        ok.xy[0, 0] = 3.0  # read-only


def _ramped_by_steps(s, limit, accel, decel):
    """The speed ramp as the recurrence it means: forward from the start, then backward from the end."""
    v2 = np.asarray(limit, float) ** 2
    for i in range(1, len(v2)):
        if accel is not None:
            v2[i] = min(v2[i], v2[i - 1] + 2.0 * accel * (s[i] - s[i - 1]))
    for i in range(len(v2) - 2, -1, -1):
        v2[i] = min(v2[i], v2[i + 1] + 2.0 * decel * (s[i + 1] - s[i]))
    return np.sqrt(v2)


@hsettings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0.01, 5.0), st.floats(0.0, 30.0)), min_size=1, max_size=60),
    st.one_of(st.none(), st.floats(0.1, 5.0)),
    st.floats(0.1, 5.0),
)
def test_ramped_speed_limit_is_the_two_pass_recurrence_and_keeps_its_rates(points, accel, decel):
    ds, limit = map(np.array, zip(*points))
    s = np.cumsum(ds) - ds[0]
    v = ramped_speed_limit(s, limit, accel, decel)
    assert np.allclose(v, _ramped_by_steps(s, limit, accel, decel), rtol=0, atol=1e-6)
    assert np.all(v <= limit + 1e-9)
    dv2 = np.diff(v**2)
    assert np.all(-dv2 <= 2.0 * decel * np.diff(s) + 1e-6)  # brakes into every limit in time
    if accel is not None:
        assert np.all(dv2 <= 2.0 * accel * np.diff(s) + 1e-6)
