"""Evaluation metrics against hand-computed episodes."""

import math

import numpy as np
import pytest

from idc_bridge.episode_log import EpisodeLog, body_accelerations, comfort_index
from idc_training.evaluate import aggregate, episode_seed, episode_split, evaluate, markdown_table


def _rec(task, outcome, steps, compute, a_lon, a_lat, shield):
    passed = outcome == "passed"
    return {
        "task": task,
        "outcome": outcome,
        "passed": passed,
        "time_to_pass_s": steps * 0.1 if passed else None,
        "junction_time_s": steps * 0.05 if passed else None,
        "collisions": int(outcome == "collision"),
        "red_light_violations": int(outcome == "red_light"),
        "compute_ms": compute,
        "a_lon": a_lon,
        "a_x": a_lon,
        "a_lat": a_lat,
        "shield": shield,
    }


def test_aggregate_by_hand():
    recs = [
        _rec("left", "passed", 80, [1.0, 2.0, 3.0, 4.0], [1.0, -1.0], [0.0, 2.0], ["pass", "corrected"]),
        _rec("left", "passed", 60, [1.0, 1.0, 1.0, 1.0], [0.0, 0.0], [0.0, 0.0], ["pass", "pass"]),
        _rec("left", "collision", 30, [1.0, 1500.0, 1.0, 1.0], [3.0, 3.0], [0.0, 0.0], ["fallback", "pass"]),
        _rec("left", "red_light", 20, [2.0, 2.0, 2.0, 2.0], [0.0, 0.0], [0.0, 0.0], ["pass", "pass"]),
    ]
    s = aggregate(recs)
    assert s["episodes"] == 4 and s["success_rate"] == 0.5
    assert s["collisions"] == 1 and s["red_light_violations"] == 1
    assert s["failures"] == 1  # one decision took 1.5 s
    assert s["time_to_pass_mean_s"] == pytest.approx(7.0) and s["time_to_pass_std_s"] == pytest.approx(1.0)
    assert s["junction_time_mean_s"] == pytest.approx(3.5) and s["junction_time_std_s"] == pytest.approx(0.5)
    # a_lon^2 mean over 8 samples = (1 + 1 + 9 + 9) / 8 = 2.5; a_lat^2 mean = 4 / 8 = 0.5
    assert s["comfort_index"] == pytest.approx(1.4 * math.sqrt(3.0))
    assert s["shield_rate"] == pytest.approx(2 / 8)
    assert s["compute_ms_max"] == 1500.0 and s["compute_ms_p50"] == pytest.approx(1.5)
    table = markdown_table({"per_task": {"left": s}, "overall": s})
    assert "| time to pass [s] | 7.00 +- 1.00 | 7.00 +- 1.00 |" in table
    assert "| time in the junction [s] | 3.50 +- 0.50 | 3.50 +- 0.50 |" in table
    assert aggregate([]) == {"episodes": 0}


def test_outcomes_by_queue_ahead_bins_the_start_queue():
    recs = [
        dict(_rec("left", o, 50, [1.0], [0.0], [0.0], ["pass"]), queue_ahead=q)
        for o, q in (
            ("passed", 0),
            ("passed", 0),
            ("passed", 2),
            ("timeout", 2),
            ("timeout", 3),
            ("timeout", 7),
            ("collision", 4),
        )
    ]
    recs.append(_rec("left", "passed", 50, [1.0], [0.0], [0.0], ["pass"]))  # a record without the count
    s = aggregate(recs)
    assert s["outcomes_by_queue_ahead"] == {
        "0": {"passed": 2},
        "2": {"passed": 1, "timeout": 1},
        "3+": {"collision": 1, "timeout": 2},
    }
    table = markdown_table({"per_task": {"left": s}, "overall": s})
    assert "| passed by queue ahead at start | 0: 2/2, 2: 1/2, 3+: 0/3 | 0: 2/2, 2: 1/2, 3+: 0/3 |" in table


def test_junction_time_counts_the_steps_inside_the_box():
    import numpy as np

    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario
    from idc_training.evaluate import junction_time_s

    sc = load_scenario(resolve_config("crossroad"))  # box +-25 m
    ego = np.zeros((6, 6))
    ego[:, 1] = [-40.0, -26.0, -24.0, 0.0, 24.9, 30.0]  # 3 of 6 states inside
    assert junction_time_s(sc, ego) == pytest.approx(0.3)


def test_collision_report_says_who_hit_whom():
    import numpy as np

    from idc_control.outcome import collision_report
    from idc_control.situation import TaskContext, VehicleArrays
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    sc = load_scenario(resolve_config("crossroad"))
    ctx = TaskContext(sc, "left")
    ego = np.array([1.875, -40.0, 3.0, 0.0, math.pi / 2, 0.0])  # heading north, before the junction
    du = sc.routes["du"].index

    v = VehicleArrays(
        np.array([1.875, 40.0]),
        np.array([-45.0, 40.0]),
        np.array([math.pi / 2] * 2),
        np.array([6.0, 0.0]),
        np.array([du, du]),
        ids=("follower", "far"),
    )
    r = collision_report(ego, v, ctx)
    assert r["other"] == "follower" and r["side"] == "rear" and r["other_route"] == "du"
    assert r["rel_lon_m"] == pytest.approx(-5.0) and not r["ego_in_junction"]
    v = VehicleArrays(
        np.array([2.4, 40.0]),
        np.array([-36.0, 40.0]),
        np.array([math.pi / 2] * 2),
        np.array([0.0, 0.0]),
        np.array([du, du]),
        ids=("leader", "far"),
    )
    assert collision_report(ego, v, ctx)["side"] == "front"
    v = VehicleArrays(
        np.array([-1.0]), np.array([-40.0]), np.array([0.0]), np.array([4.0]), np.array([du]), ids=("crossing",)
    )
    r = collision_report(ego, v, ctx)
    assert r["side"] == "left" and r["rel_lat_m"] == pytest.approx(2.875)
    assert collision_report(ego, VehicleArrays.empty(), ctx) is None


def test_aggregate_counts_collisions_by_side_and_by_the_other_vehicles_route():
    recs = [_rec("left", "collision", 30, [1.0], [0.0], [0.0], ["pass"]) for _ in range(3)]
    recs[0]["collision"] = {"side": "rear", "ego_in_junction": True, "other_route": "dl"}
    recs[1]["collision"] = {"side": "rear", "ego_in_junction": True, "other_route": "rd"}
    recs[2]["collision"] = {"side": "front", "ego_in_junction": False, "other_route": "rd"}
    assert aggregate(recs)["collision_sides"] == {"front": 1, "rear in junction": 2}
    assert aggregate(recs)["collision_routes"] == {"dl": 1, "rd": 2}


def test_episodes_are_dealt_once_to_jobs_and_seeded_by_seed_task_and_number_alone():
    jobs = episode_split(("left", "right"), episodes=5, workers=2)
    assert jobs == [("left", [0, 2, 4]), ("left", [1, 3]), ("right", [0, 2, 4]), ("right", [1, 3])]
    assert episode_split(("left",), episodes=1, workers=2) == [("left", [0])]  # no empty job
    seeds = {(s, t, k): episode_seed(s, t, k) for s in (0, 1) for t in range(3) for k in range(50)}
    assert len(set(seeds.values())) == len(seeds)  # every episode its own traffic
    assert all(0 <= v < 2**31 for v in seeds.values())  # a SUMO --seed
    with pytest.raises(ValueError, match="non-negative"):
        episode_seed(0, 0, -1)


def test_evaluate_refuses_an_unknown_task_by_name_before_any_worker(tmp_path):
    out = tmp_path / "ev"
    with pytest.raises(
        KeyError, match=r"crossroad.yaml: unknown task 'uturn'; expected one of \['left', 'right', 'straight'\]"
    ):
        evaluate("scenarios/crossroad.yaml", ("left", "uturn"), "idc", episodes=2, seed=0, out=out)
    assert not out.exists()  # nothing started, nothing written


@pytest.mark.parametrize("warm_up", [float("nan"), -1.0, float("inf")])
def test_evaluate_refuses_a_bad_warm_up_before_any_worker(tmp_path, warm_up):
    out = tmp_path / "ev"
    with pytest.raises(ValueError, match="--warm-up must be a finite number of seconds >= 0"):
        evaluate("scenarios/crossroad.yaml", ("left",), "idc", episodes=1, seed=0, out=out, warm_up_s=warm_up)
    assert not out.exists()


def _drive(x0, commands):
    """States F_ego passes through from ``x0`` under ``commands`` (one state per command, as logged)."""
    from idc_control.vehicle import VehicleParams, ego_step

    x, states = np.asarray(x0, float), []
    for u in commands:
        states.append(x)
        x = ego_step(x, np.asarray(u, float), VehicleParams())
    return np.array(states), np.asarray(commands, float)


def test_body_accelerations_count_what_the_car_does_not_what_is_commanded():
    # standing with the brake held, then pulling away at +1 m/s^2
    a_x, a_y = body_accelerations(*_drive(np.zeros(6), [[0.0, -3.0], [0.0, -3.0], [0.0, 1.0], [0.0, 1.0]]))
    assert a_x == pytest.approx([0.0, 0.0, 1.0, 1.0]) and a_y == pytest.approx([0.0] * 4)
    # braking at -3 from 0.2 m/s stops within the step: -2 m/s^2, then 0; the last step has no next state
    a_x, _ = body_accelerations(*_drive([0.0, 0.0, 0.2, 0.0, 0.0, 0.0], [[0.0, -3.0], [0.0, -3.0]]))
    assert a_x == pytest.approx([-2.0, 0.0])
    a_x, _ = body_accelerations(np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]]), np.array([[0.0, -3.0]]))
    assert a_x == pytest.approx([-1.0])
    # turning at 5 m/s: a_x is the command (the v_lat * omega part of dv/dt is not the body's), a_y = v omega
    states, commands = _drive([0.0, 0.0, 5.0, 0.0, 0.0, 0.3], [[0.1, 0.5], [0.1, 0.5], [0.1, 0.5]])
    a_x, a_y = body_accelerations(states, commands)
    assert a_x == pytest.approx([0.5, 0.5, 0.5]) and a_y == pytest.approx(states[:, 2] * states[:, 5])
    assert a_y[0] == pytest.approx(1.5)
    assert comfort_index(a_x, a_y) == pytest.approx(1.4 * math.sqrt(np.mean(a_x**2) + np.mean(a_y**2)))
    assert comfort_index([], []) == 0.0
    with pytest.raises(ValueError, match="2 states but 1 commands"):
        body_accelerations(np.zeros((2, 6)), np.zeros((1, 2)))
    # the episode summary uses the same numbers
    log = EpisodeLog("left", "timeout", 3, ego=states.tolist(), command=commands.tolist())
    assert log.summary()["comfort_index"] == pytest.approx(comfort_index(a_x, a_y))


def test_evaluate_refuses_a_negative_seed_before_any_worker(tmp_path):
    with pytest.raises(ValueError, match="--seed must be >= 0"):
        evaluate("scenarios/crossroad.yaml", ("left",), "idc", episodes=1, seed=-1, out=tmp_path / "ev")
    assert not (tmp_path / "ev").exists()
