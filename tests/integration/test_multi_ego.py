"""Exp. 3, distributed control (idc_training.multi_ego): egos on several arms in one SUMO.

libsumo is one simulation per process: every test closes its simulation before the next opens one.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from idc_bridge.sumo_sim import EGO_ID, SumoSim
from idc_planning.scenario import scenario_from_mapping
from idc_planning.settings import load_yaml
from idc_training.config import EnvSettings
from idc_training.multi_ego import (
    EgoSpec,
    EgoView,
    MultiEgoSettings,
    TaskFrame,
    make_egos,
    run_episode_multi,
    run_multi_ego,
    symmetry_problems,
)

SUMMARY_KEYS = {
    "episodes",
    "egos_per_episode",
    "collisions_among_egos",
    "collisions_with_traffic",
    "success_rate",
    "time_to_pass_mean_s",
    "per_ego",
}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sumo_cache")


@pytest.fixture
def sim_of(cache):
    sims = []

    def make(scenario, **kw):
        sims.append(SumoSim(scenario, cache_dir=cache, **kw))
        return sims[-1]

    yield make
    for s in sims:
        s.close()


def test_task_frame_maps_lanes_routes_and_signal_groups(crossroad):
    south_left = crossroad.lanes["south_in_0"]
    for arm, k, left_route, ns_group in (
        ("south", 0, "dl", "ns"),
        ("east", 1, "rd", "ew"),
        ("north", 2, "ur", "ns"),
        ("west", 3, "lu", "ew"),
    ):
        f = TaskFrame(crossroad, "south", arm)
        assert f.k == k
        x, y, h = f.to_world(*south_left.end, south_left.heading)
        lane = crossroad.lanes[f"{arm}_in_0"]
        assert np.allclose([x, y], lane.end) and math.isclose(math.cos(h - lane.heading), 1.0)
        assert np.allclose(f.to_task(x, y, h), (*south_left.end, south_left.heading))
        assert f.route_to_world["dl"] == left_route
        # a vehicle on the ego's own world route is on the task route in its frame
        assert f.route_to_task[crossroad.routes[left_route].index] == crossroad.routes["dl"].index
        assert f.group_to_world["ns"] == ns_group and f.group_to_world["right"] == "right"


def test_symmetry_checked_not_assumed(crossroad, repo_root):
    assert all(symmetry_problems(crossroad, k) == [] for k in range(4))
    data = load_yaml(repo_root / "config" / "scenarios" / "crossroad.yaml")
    data["signals"]["plan"][2]["duration_s"] = 20.0  # ew green shorter than ns green
    uneven = scenario_from_mapping(data, "uneven plan")
    assert symmetry_problems(uneven, 1) and not symmetry_problems(uneven, 2)
    with pytest.raises(ValueError, match="no symmetry"):
        TaskFrame(uneven, "south", "east")
    data = load_yaml(repo_root / "config" / "scenarios" / "crossroad.yaml")
    data["traffic"]["route_overrides"] = {"ud": 600.0}
    assert any("flow of" in p for p in symmetry_problems(scenario_from_mapping(data, "uneven flow"), 2))


def test_two_egos_see_each_other_with_their_routes(sim_of, crossroad):
    sim = sim_of(crossroad, flow_scale=0.0)
    sim.add_ego(5.625, -40.0, math.pi / 2, 5.0, "du", ego_id="a")
    sim.add_ego(-1.875, 40.0, -math.pi / 2, 4.0, "ur", ego_id="b")
    sim.step()
    for me, other, route, xy in (("a", "b", "ur", (-1.875, 40.0)), ("b", "a", "du", (5.625, -40.0))):
        v = sim.vehicles(me)
        assert list(v.ids) == [other]
        assert v.route[0] == crossroad.routes[route].index
        assert np.allclose([v.x[0], v.y[0]], xy)
        assert sim.ego_pose(me) is not None
    assert sorted(sim.vehicles(EGO_ID).ids) == ["a", "b"]  # the single-ego default sees both as vehicles
    # the north-arm ego's view, rotated by 180 deg: the south straight-goer is an oncoming ud vehicle in its frame
    view = EgoView(sim, TaskFrame(crossroad, "south", "north"), "b")
    v = view.vehicles()
    assert v.route[0] == crossroad.routes["ud"].index
    assert np.allclose([v.x[0], v.y[0], math.sin(v.heading[0])], [-5.625, 40.0, -1.0])
    sim.remove_vehicles(["a"])  # egos are not traffic: only remove_ego takes them out
    assert "a" in sim.vehicles("b").ids
    sim.remove_ego("a")
    sim.step()
    assert len(sim.vehicles("b")) == 0 and sim.ego_ids == ("b",)


def test_traffic_queues_behind_every_ego(sim_of, crossroad):
    sim = sim_of(crossroad, seed=2)
    poses = {f"e{i}": crossroad.lanes[f"south_in_{i}"].end + np.array([0.0, -35.0]) for i in range(3)}
    for (eid, xy), route in zip(poses.items(), ("dl", "du", "dr")):
        sim.add_ego(xy[0], xy[1], math.pi / 2, 0.0, route, ego_id=eid)
    south = {crossroad.routes[r].index for r in ("dl", "du", "dr")}
    queued = 0
    while sim.time < 25.0:
        for eid, xy in poses.items():
            sim.move_ego(xy[0], xy[1], math.pi / 2, 0.0, ego_id=eid)
        sim.step()
        v = sim.vehicles("none")
        mine = np.isin(v.route, list(south)) & ~np.isin(np.asarray(v.ids), list(poses))
        assert not np.any(v.y[mine] > -60.0 + 2.4), "a vehicle went through a stopped ego"
        queued = max(queued, int(np.sum(mine & (v.speed < 0.1))))
    assert queued >= 2


def test_rotated_ego_is_the_south_ego_half_a_cycle_later(sim_of, crossroad):
    """Empty roads: the east-arm ego started 30 s later (ew green) drives exactly as the south-arm ego did."""
    settings = MultiEgoSettings(env=EnvSettings(warm_up_s=0.0, max_episode_steps=200))
    start = (5.625, -40.0, 6.0, 0.0, math.pi / 2, 0.0)
    logs = {}
    for arm, delay_s in (("south", 0.0), ("east", 0.5 * crossroad.cycle_s)):
        sim = sim_of(crossroad, seed=1, flow_scale=0.0)
        egos = make_egos(crossroad, [EgoSpec("straight", arm, start=start)], sim, settings, seed=1)
        sim.warm_up(delay_s)
        rec = run_episode_multi(egos)[0]
        logs[arm] = (rec["outcome"], np.asarray(egos[0].log.ego), np.asarray(egos[0].world))
        sim.close()
    assert logs["south"][0] == logs["east"][0]
    assert logs["south"][1].shape == logs["east"][1].shape
    assert np.allclose(logs["south"][1], logs["east"][1], atol=1e-6)  # task frame: the same run
    w_s, w_e = logs["south"][2], logs["east"][2]
    assert np.allclose(w_e[:, 0], -w_s[:, 1]) and np.allclose(w_e[:, 1], w_s[:, 0])  # rotated by +90 deg


def test_collision_between_egos_is_counted_among_egos(cache, crossroad, tmp_path):
    settings = MultiEgoSettings(env=EnvSettings(warm_up_s=0.0, flow_scale=0.01, max_episode_steps=20))
    egos = [
        EgoSpec("left", "south", start=(1.875, -40.0, 2.0, 0.0, math.pi / 2, 0.0)),
        EgoSpec("straight", "south", start=(3.3, -40.0, 2.0, 0.0, math.pi / 2, 0.0)),
    ]  # centres 1.4 m apart
    s = run_multi_ego(crossroad, egos, 1, 3, tmp_path, settings, cache_dir=cache, progress=False)
    assert s["collisions_among_egos"] == 1
    assert s["collisions_with_traffic"] == 0
    assert s["outcomes"] == {"collision": 2}
    assert all(e["collisions_with_egos"] == 1 for e in s["per_ego"].values())
    recs = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["hit_egos"][0] for r in recs) == sorted(r["ego_sim_id"] for r in recs)


def test_short_run_from_the_cli_writes_summary_and_plot(tmp_path):
    from idc_training.cli import main

    out = tmp_path / "exp3"
    assert (
        main(
            [
                "exp3",
                "--episodes",
                "1",
                "--seed",
                "1",
                "--egos",
                "south.left,north.left",
                "--warm-up",
                "5",
                "--max-steps",
                "10",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert s["episodes"] == 1 and s["egos_per_episode"] == 2
    assert set(s["per_ego"]) == {"south.left", "north.left"} and s["rotation_deg"]["north.left"] == 180
    assert (out / "trajectories.png").stat().st_size > 10_000
