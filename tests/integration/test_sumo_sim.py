"""SUMO co-simulation: traffic lights, flows, ego placement, collisions, robustness (libsumo, one at a time).

libsumo is a process-wide singleton: every test gets its simulation from the ``make_sim`` fixture, which
closes it after the test, and no test opens two at once.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time

import numpy as np
import pytest

from idc_bridge.sumo_sim import EGO_ID, SumoSim, SumoSimError, benchmark
from idc_planning.scenario import LIGHT_CODE, scenario_from_mapping
from idc_planning.settings import load_yaml


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sumo_cache")


@pytest.fixture
def make_sim(cache):
    sims: list[SumoSim] = []

    def make(scenario, **kw):
        kw.setdefault("cache_dir", cache)
        sim = SumoSim(scenario, **kw)
        sims.append(sim)
        return sim

    yield make
    for s in sims:
        s.close()


def _point_segment_distance(p, a, b):
    d = b - a
    t = np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * d)))


def _check_lights_over_cycle(sim, scenario):
    while sim.time < scenario.cycle_s + 1.0:
        t = sim.step()
        tl = sim.traffic_lights()
        expected = scenario.signal_state(t)
        assert set(tl) == set(expected)
        assert sim.light_states() == expected
        for g, (code, remaining) in tl.items():
            assert code == LIGHT_CODE[expected[g]], (t, g)
            if math.isfinite(remaining):
                assert scenario.signal_state(t + remaining - 0.05)[g] == expected[g], (t, g, remaining)
                assert scenario.signal_state(t + remaining + 0.05)[g] != expected[g], (t, g, remaining)
            else:
                assert all(scenario.signal_state(t + k)[g] == expected[g] for k in range(int(scenario.cycle_s)))


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_traffic_lights_follow_plan(make_sim, scenarios, name):
    sc = scenarios[name]
    _check_lights_over_cycle(make_sim(sc, flow_scale=0.0), sc)


def test_traffic_lights_respect_offset(make_sim, repo_root):
    data = load_yaml(repo_root / "config" / "scenarios" / "testroad.yaml")
    data["signals"]["offset_s"] = 7.3
    sc = scenario_from_mapping(data, "testroad+offset")
    _check_lights_over_cycle(make_sim(sc, flow_scale=0.0), sc)


@pytest.mark.parametrize("name", ["crossroad", "testroad"])
def test_flows_produce_every_route_from_its_entry_arm(make_sim, scenarios, name):
    sc = scenarios[name]
    sim = make_sim(sc, seed=3)
    first_seen: dict[str, tuple[int, np.ndarray]] = {}
    while sim.time < 150.0:
        sim.step()
        v = sim.vehicles()
        for i, vid in enumerate(v.ids):
            if vid not in first_seen:
                first_seen[vid] = (int(v.route[i]), np.array([v.x[i], v.y[i]]))
    by_index = {r.index: r for r in sc.routes.values()}
    seen_routes = {r for r, _ in first_seen.values()}
    assert seen_routes == set(by_index), f"missing routes {set(by_index) - seen_routes}"
    for vid, (ridx, p) in first_seen.items():
        route = by_index[ridx]
        # the vehicle appeared on one of its route's entry lanes
        d = min(_point_segment_distance(p, sc.lanes[ln].start, sc.lanes[ln].end) for ln in route.entry_lanes)
        assert d < 0.5, (vid, route.code, p)
    v = sim.vehicles()
    assert np.all((v.heading > -math.pi) & (v.heading <= math.pi))
    assert np.all(v.length == sc.spec.traffic.vehicle.length_m)
    assert np.all(v.width == sc.spec.traffic.vehicle.width_m)


def test_step_and_read_time(make_sim, scenarios, capsys):
    sim = make_sim(scenarios["crossroad"])
    sim.warm_up(100.0)
    stats = benchmark(sim, 300)
    with capsys.disabled():
        print(
            f"\nSUMO crossroad: {stats['vehicles']:.0f} vehicles, step {stats['step_ms']:.3f} ms, "
            f"read {stats['read_ms']:.3f} ms"
        )
    # 8 routes at 800 veh/h and the 4 unprotected left turns at 150 veh/h keep about 80 vehicles on the
    # network; an empty or stalled network (no flows, broken routes) has far fewer. Timing is printed only:
    # speed is measured by the benchmarks, not asserted.
    assert stats["vehicles"] > 60


POSES = [
    (5.625, -60.0, math.pi / 2, 5.0),  # south entry lane
    (5.625, -26.0, math.pi / 2, 6.0),  # before the stop line
    (3.0, -10.0, 1.9, 7.0),  # inside the junction, turning
    (0.0, 0.0, math.pi * 3 / 4, 7.0),  # junction centre
    (-12.0, 4.0, 2.9, 6.0),  # inside the junction, heading west-north-west
    (-40.0, 5.625, math.pi, 8.0),  # west exit lane (heading +pi)
    (-40.0, 5.625, -math.pi + 1e-4, 8.0),
]


def test_ego_placement_reads_back(make_sim, scenarios):
    sc = scenarios["crossroad"]
    sim = make_sim(sc)
    sim.warm_up(5.0)
    assert sim.add_ego(*POSES[0], route_code="dl")
    for pose in POSES:
        assert sim.move_ego(*pose)
        sim.step()
        got = sim.ego_pose()
        assert got is not None, pose
        assert got[0] == pytest.approx(pose[0], abs=0.01) and got[1] == pytest.approx(pose[1], abs=0.01)
        assert abs(math.remainder(got[2] - pose[2], 2 * math.pi)) < 1e-3, (pose, got)
        assert got[3] == pytest.approx(pose[3], abs=1e-6)
        assert EGO_ID not in sim.vehicles().ids
    assert not [e for e in sim.events if e.kind.startswith("ego")]
    sim.remove_ego()
    sim.step()
    assert sim.ego_pose() is None


def test_ego_far_off_road_does_not_raise(make_sim, scenarios):
    sim = make_sim(scenarios["crossroad"])
    sim.add_ego(5.625, -60.0, math.pi / 2, 5.0, "du")
    sim.step()
    sim.move_ego(5000.0, 5000.0, 0.0, 1.0)
    sim.step()
    sim.step()
    assert any(e.kind in ("ego_off_road", "ego_place_failed", "ego_removed") for e in sim.events)
    # back on the road: placement works again
    sim.move_ego(5.625, -50.0, math.pi / 2, 5.0)
    sim.step()
    got = sim.ego_pose()
    assert got is not None and got[1] == pytest.approx(-50.0, abs=0.01)


def test_ego_re_added_after_sumo_removed_it(make_sim, scenarios):
    sc = scenarios["crossroad"]
    sim = make_sim(sc, flow_scale=0.0)
    sim.add_ego(5.625, -60.0, math.pi / 2, 5.0, "du")
    sim.step()
    sim._api.vehicle.remove(EGO_ID)  # as if SUMO had removed it
    sim.step()
    assert any(e.kind == "ego_removed" for e in sim.events)
    assert sim.ego_pose() is None
    assert sim.move_ego(5.625, -40.0, math.pi / 2, 5.0)
    sim.step()
    got = sim.ego_pose()
    assert got is not None and got[1] == pytest.approx(-40.0, abs=0.01)


def test_ego_collisions_with_sumo_vehicles(make_sim, scenarios):
    sc = scenarios["crossroad"]
    sim = make_sim(sc)
    sim.warm_up(30.0)
    v = sim.vehicles()
    assert len(v) > 0
    # a vehicle on the ego's route: SUMO checks collisions lane by lane, and the ego is mapped onto its route
    on_route = np.flatnonzero(v.route == sc.routes["du"].index)
    assert len(on_route) > 0
    k = int(on_route[0])
    target = v.ids[k]
    res = sim.ego_collisions(v.x[k] + 1.0, v.y[k], v.heading[k], 4.8, 2.0, v)
    assert k in res.indices.tolist()
    res = sim.ego_collisions(1e4, 1e4, 0.0, 4.8, 2.0, v)
    assert res.indices.size == 0 and not res.sumo_collision
    # put the ego on top of a SUMO vehicle: our check and SUMO's both report it
    sim.add_ego(v.x[k], v.y[k], v.heading[k], 0.0, "du")
    sim.step()
    v = sim.vehicles()
    x, y, h, _ = sim.ego_pose()
    res = sim.ego_collisions(x, y, h, 4.8, 2.0)
    if target in v.ids:
        assert v.ids.index(target) in res.indices.tolist()
    assert res.indices.size > 0
    assert res.sumo_collision or any(e.kind == "collision" for e in sim.events)


def test_second_libsumo_instance_raises(make_sim, scenarios):
    sim = make_sim(scenarios["crossroad"], flow_scale=0.0)
    with pytest.raises(SumoSimError, match="singleton"):
        SumoSim(scenarios["crossroad"], cache_dir=sim.files.folder.parent, flow_scale=0.0)
    sim.step()  # the first one is unaffected
    sim.close()
    with make_sim(scenarios["crossroad"], flow_scale=0.0) as again:  # after close, a new one may start
        again.step()


def test_deterministic_for_seed(make_sim, scenarios):
    sc = scenarios["testroad"]
    runs = []
    for _ in range(2):
        with make_sim(sc, seed=7) as sim:
            sim.warm_up(40.0)
            v = sim.vehicles()
            runs.append((len(v), np.round(np.sort(v.x), 6).tolist()))
    assert runs[0] == runs[1]


def _worker(args):
    path, cache, seconds = args
    from idc_bridge.sumo_sim import SumoSim
    from idc_planning.scenario import load_scenario

    with SumoSim(load_scenario(path), cache_dir=cache) as sim:
        sim.warm_up(seconds)
        return len(sim.vehicles())


def test_worker_processes_each_own_a_sim(repo_root, cache):
    path = repo_root / "config" / "scenarios" / "crossroad.yaml"
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        counts = pool.map(_worker, [(path, cache, 20.0), (path, cache, 30.0)])
    assert all(c > 0 for c in counts)


def test_traci_backend(make_sim, scenarios):
    sc = scenarios["crossroad"]
    t0 = time.perf_counter()
    sim = make_sim(sc, backend="traci")
    sim.warm_up(10.0)
    assert sim.backend == "traci"
    assert len(sim.vehicles()) > 0
    assert sim.traffic_lights()["ns"][0] == LIGHT_CODE[sc.signal_state(sim.time)["ns"]]
    sim.add_ego(5.625, -40.0, math.pi / 2, 5.0, "du")
    sim.step()
    assert sim.ego_pose()[1] == pytest.approx(-40.0, abs=0.01)
    assert time.perf_counter() - t0 < 60


def _closest_crossing_approach(sim, seconds: float, route: str = "lr") -> float:
    """Smallest centre distance [m] of a vehicle of ``route`` (default the eastbound through traffic) to the ego
    standing on the south-north through path at (5.625, -5.625), which both cross."""
    best = math.inf
    index = sim.scenario.routes[route].index
    while sim.time < seconds:
        sim.move_ego(5.625, -5.625, math.pi / 2, 0.0)
        sim.step()
        veh = sim.vehicles()
        ew = veh.route == index
        if ew.any():
            best = min(best, float(np.hypot(veh.x[ew] - 5.625, veh.y[ew] + 5.625).min()))
    return best


def _traffic(sc, **vehicle):
    from dataclasses import replace

    veh = replace(sc.spec.traffic.vehicle, **vehicle)
    return replace(sc, spec=replace(sc.spec, traffic=replace(sc.spec.traffic, vehicle=veh)))


@pytest.mark.parametrize("brake", [True, False])
def test_left_turners_brake_for_an_ego_in_their_way_with_brake_for_ego(make_sim, scenarios, brake):
    """SUMO's left-turners ignore vehicles inside the junction (junction_foe_ignore_prob 1, against deadlocks):
    the westbound ones turning south drive into an ego standing on their arc, unless ``brake_for_ego`` (the
    crossroad's default) makes their drivers brake for it (the present-pose rule alone: without
    ``brake_for_ego_path_m``, which would keep them at their stop line)."""
    sim = make_sim(_traffic(scenarios["crossroad"], brake_for_ego=brake, brake_for_ego_path_m=0.0))
    sim.warm_up(20.0)
    assert sim.add_ego(5.625, -5.625, math.pi / 2, 0.0, "du")
    closest = _closest_crossing_approach(sim, 118.0, route="rd")  # two E-W greens, 150 veh/h turning
    if brake:
        assert 3.0 < closest < 12.0, closest  # they came, and stopped short of it
    else:
        assert closest < 2.5, closest


@pytest.mark.parametrize("path_m", [45.0, 0.0])
def test_the_next_phase_waits_before_the_junction_for_an_ego_clearing_it(make_sim, scenarios, path_m):
    """A left-turning ego (dl) still standing in the E-W lanes when E-W turns green: with ``brake_for_ego_path_m``
    (the crossroad's default) the eastbound cars wait at their stop line, since its path ahead crosses their lanes;
    without it they drive up to it (the present-pose rule stops them a few metres short, in its way)."""
    sim = make_sim(_traffic(scenarios["crossroad"], brake_for_ego_path_m=path_m))
    sim.warm_up(20.0)
    ego = (-8.0, -4.5, math.radians(140.0))
    assert sim.add_ego(*ego, 0.0, "dl")
    best = {"lr": math.inf, "lu": math.inf}
    while sim.time < 58.0:  # on through the E-W green (30-55 s)
        sim.move_ego(*ego, 0.0)
        sim.step()
        veh = sim.vehicles()
        for code in best:
            own = veh.route == sim.scenario.routes[code].index
            if own.any():
                best[code] = min(best[code], float(np.hypot(veh.x[own] - ego[0], veh.y[own] - ego[1]).min()))
    if path_m > 0.0:
        assert min(best.values()) > 15.0, best  # at the stop line, 19-20 m away
    else:
        assert min(best.values()) < 12.0, best


def test_the_ego_path_ahead_turns_on_its_route_arc_until_the_exit_heading():
    from idc_bridge.sumo_sim import ego_path_ahead

    r = 26.875
    # from the south entry, heading north, turning left about the corner (-25, -25): on the arc, then west
    p = ego_path_ahead((1.875, -25.0, math.pi / 2, 3.0), 1.0 / r, math.pi, 60.0, 1.0)
    on_turn = p[:, 2] < math.pi - 1e-9
    np.testing.assert_allclose(np.hypot(p[on_turn, 0] + 25.0, p[on_turn, 1] + 25.0), r, atol=1e-9)
    assert p[-1, 2] == pytest.approx(math.pi) and p[-1, 1] == pytest.approx(1.875)  # straight on, west
    assert p[-1, 0] == pytest.approx(-25.0 - (60.0 - r * math.pi / 2))
    assert (p[:, 3] == 0.0).all()
    # already at the exit heading: straight on at once
    q = ego_path_ahead((-20.0, 1.875, math.pi, 0.0), 1.0 / r, math.pi, 4.0, 2.0)
    np.testing.assert_allclose(q[:, :3], [[-22.0, 1.875, math.pi], [-24.0, 1.875, math.pi]], atol=1e-12)


def test_crossing_phases_are_the_groups_never_green_together(scenarios):
    sc = scenarios["crossroad"]
    assert sc.crossing_phases("ns", "ew") and sc.crossing_phases("ew", "ns")
    assert not sc.crossing_phases("ns", "right") and not sc.crossing_phases("ns", "ns")


@pytest.mark.parametrize("yields", [True, False])
def test_through_traffic_waits_for_the_ego_inside_the_junction(make_sim, scenarios, yields):
    """With ``through_foe_ignore_prob`` 0 (the crossroad's default) straight traffic at its green stops for an
    ego still standing in the box on its path; at 1 it drives into it (SUMO's jmIgnoreJunctionFoeProb). SUMO's
    own junction model alone: ``brake_for_ego`` off."""
    sc = _traffic(
        scenarios["crossroad"],
        through_foe_ignore_prob=0.0 if yields else 1.0,
        through_ignores_left_turners=True,
        brake_for_ego=False,
    )
    sim = make_sim(sc)
    sim.warm_up(20.0)  # N-S green: the ego (on the south-north through path) is in the box legally
    assert sim.add_ego(5.625, -5.625, math.pi / 2, 0.0, "du")
    closest = _closest_crossing_approach(sim, 58.0)  # on through the E-W green (30-55 s)
    if yields:
        assert closest > 5.0, closest
    else:
        assert closest < 2.5, closest


@pytest.mark.parametrize("arrivals", ["regular", "poisson"])
def test_flow_arrivals_are_equally_spaced_or_random_at_the_same_mean(make_sim, scenarios, arrivals):
    from dataclasses import replace

    sc = scenarios["crossroad"]
    sc = replace(sc, spec=replace(sc.spec, traffic=replace(sc.spec.traffic, arrivals=arrivals)))
    sim = make_sim(sc)
    first_seen: dict[str, float] = {}
    while sim.time < 900.0:
        sim.step()
        for vid in sim.vehicles().ids:
            first_seen.setdefault(vid, sim.time)
    # right-turners at 800 veh/h: always green, no queue back to the insertion point delays them
    departs = np.sort([t for vid, t in first_seen.items() if vid.startswith("dr.")])
    headway = np.diff(departs[departs > 60.0])
    assert headway.mean() == pytest.approx(4.5, rel=0.25)
    cv = headway.std() / headway.mean()
    assert (cv < 0.1) if arrivals == "regular" else (cv > 0.6), cv


def test_oncoming_traffic_at_800_veh_per_hour_leaves_the_standing_left_turner_no_gap(crossroad, make_sim):
    """The scenario fact behind the left turn's waiting: in N-S green, the opposing straight lane discharges its
    queue and then carries 800 veh/h, and the gap test never lets an ego standing at the yield wall go; at a
    third of the flow it does for a good part of the green (the counter counts real windows)."""
    from idc_bridge.sumo_cli import GapCounter

    shares = {}
    for scale in (1.0, 0.3):
        sim = make_sim(crossroad, seed=3, flow_scale=scale)
        gaps = GapCounter(crossroad, "left")
        while sim.time < 60.0 + 180.0:  # 3 signal cycles after a minute's warm-up
            sim.step()
            if sim.time > 60.0:
                gaps.update(sim.vehicles(), sim.light_states())
        sim.close()
        assert gaps.green_steps == pytest.approx(3 * 250, abs=20)  # 25 s of N-S green a cycle
        shares[scale] = gaps.open_steps / gaps.green_steps
    assert shares[1.0] < 0.02
    assert shares[0.3] > 0.15


def test_gap_counter_refuses_a_task_that_gives_way_to_nobody(crossroad):
    from idc_bridge.sumo_cli import GapCounter

    with pytest.raises(SystemExit, match="gives way to no route"):
        GapCounter(crossroad, "straight")
