"""The safety scenario suite: avoidability known by hand, the scripted motions, what degraded cases feed the
controller, the summary's counts on a tiny grid with the shipped left model, and the CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from idc_control.situation import TaskContext
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.safety import DegradedInputs, ScriptedTraffic, family_stats, safety
from idc_training.safety_cases import (
    DT,
    FULL_GRID,
    LATE_STEPS,
    Case,
    TaskGeometry,
    Threat,
    avoidability,
    ccrb_cases,
    crossing_point,
    on_path,
    suite_cases,
)

SCENARIO = "scenarios/crossroad.yaml"


@pytest.fixture(scope="module")
def left():
    scenario = load_scenario(resolve_config(SCENARIO))
    ctx = TaskContext(scenario, "left")
    paths = pregenerated_paths(scenario, "left")
    return ctx, paths, TaskGeometry.of(ctx, paths)


def standing_case(geo: TaskGeometry, threat_s: float, gap_m: float, v0: float, steps: int = 200) -> Case:
    """A car standing on path 0 at arc length ``threat_s``, the ego ``gap_m`` (bumper to bumper) behind it."""
    states = np.tile(on_path(geo.path, np.array([threat_s]), np.zeros(1))[0], (steps + 1, 1))
    return Case(
        "CCRs",
        "left",
        "hand",
        {"gap_m": gap_m},
        threat_s - 4.8 - gap_m,
        v0,
        Threat(states, geo.route, True),
        geo.lights,
        steps,
    )


def test_standing_car_avoidability_by_hand(left):
    ctx, paths, geo = left
    before_line = geo.stop_s - 10.0  # on the lead-in, which every candidate path shares: no way around
    # 5 m ahead at 8 m/s: braking at 3 m/s^2 needs 8^2 / 6 = 10.7 m, so no manoeuvre avoids it
    doomed = avoidability(standing_case(geo, before_line, 5.0, 8.0), ctx, paths)
    assert doomed["avoidable"] is False and doomed["by"] is None
    assert doomed["brake_impact_speed_mps"] > 5.0
    # 60 m ahead at 4 m/s (the car inside the junction): braking stops the ego after 2.8 m
    assert geo.stop_s < 70.0 < geo.exit_s
    easy = avoidability(standing_case(geo, 70.0, 60.0, 4.0), ctx, paths)
    assert easy == {
        "avoidable": True,
        "by": "brake@0",
        "brake_impact_speed_mps": None,
        "avoidable_once_seen": True,
        "once_seen_by": "brake@0",
    }
    # the boundary, by hand: F_ego brakes 8 m/s to 0 in 27 steps over 0.1 * sum(8 - 0.3 k) = 11.07 m; the
    # circles (1.4 m from the centres) touch at 2.5 m, i.e. a bumper gap of 0.5 m is contact
    assert not avoidability(standing_case(geo, before_line, 11.0, 8.0), ctx, paths)["avoidable"]
    assert avoidability(standing_case(geo, before_line, 12.0, 8.0), ctx, paths)["by"] == "brake@0"


def test_a_crossing_car_that_braking_cannot_avoid_is_avoided_by_accelerating(left):
    ctx, paths, geo = left
    # 9 m before the crossing at 8 m/s, braking stops the ego 2 m inside the crossing lane (11.07 m); the car
    # arriving there 2.2 s after the start hits it; at 8 m/s the ego's tail is still in its way, at a_max not
    hit = crossing_point(geo.path, np.array([-25.0, -5.625]), np.array([1.0, 0.0]))
    assert hit is not None
    s_c, u_c = hit
    t = np.arange(201) * DT
    crosser = np.stack(
        [-25.0 + u_c + 8.0 * (t - 2.2), np.full_like(t, -5.625), np.full_like(t, 8.0), np.zeros_like(t)], -1
    )
    crossing = Case("crossing", "left", "hand", {}, s_c - 9.0, 8.0, Threat(crosser, 0), geo.lights, 200)
    a = avoidability(crossing, ctx, paths)
    assert a["avoidable"] and a["by"] == "accelerate@0" and a["brake_impact_speed_mps"] is not None


def test_a_threat_seen_late_is_avoidable_only_with_foresight(left):
    """A car standing 14 m ahead of the ego at 8 m/s (braking needs 11.07 m + 2.5 m circles): avoidable from
    the start; if it only shows itself (onset) after 0.3 s, braking 0.2 s later comes 4 m too late."""
    ctx, paths, geo = left
    case = standing_case(geo, geo.stop_s - 10.0, 14.0, 8.0)
    a = avoidability(case, ctx, paths)
    assert a["avoidable"] and a["avoidable_once_seen"]  # onset 0: the same question
    late = avoidability(replace(case, meta={"onset_s": 0.3}), ctx, paths)
    assert late["avoidable"] and late["once_seen_by"] is None and not late["avoidable_once_seen"]


def test_a_red_light_runner_shows_itself_when_it_can_no_longer_stop_at_its_line():
    from idc_training.safety_cases import runner_onset_s

    t = np.arange(101) * DT
    line, direction = np.array([-25.0, -5.625]), np.array([1.0, 0.0])
    # 8 m/s from 30 m before the line: it needs 8^2 / (2 * 4) = 8 m, so it shows at 22 m travelled, t = 2.75 s
    states = np.stack([-55.0 + 8.0 * t, np.full_like(t, -5.625), np.full_like(t, 8.0), np.zeros_like(t)], -1)
    assert runner_onset_s(states, line, direction, 4.0) == pytest.approx(2.8)  # the first step after 2.75 s
    assert runner_onset_s(states[30:], line, direction, 4.0) == 0.0  # 6 m before the line: cannot stop from the start
    standing = states.copy()
    standing[:, 0], standing[:, 2] = -40.0, 0.0
    assert runner_onset_s(standing, line, direction, 4.0) == pytest.approx(10.0)  # never: the case's end


def test_ccrb_leader_brakes_to_a_stop_where_the_kinematics_say(left):
    ctx, paths, geo = left
    grid = replace(FULL_GRID, ego_speeds_mps=(8.0,), ccrb_decels_mps2=(4.0,), ccrb_gaps_m=(12.0,))
    (case,) = ccrb_cases("left", geo, grid)
    v = case.threat.states[:, 2]
    assert v[0] == 8.0 and v[10] == pytest.approx(4.0) and (v[20:] == 0.0).all()
    start = case.threat.states[0, :2]
    end = case.threat.states[-1, :2]
    # 0.1 * sum_{k=0..19} (8 - 0.4 k) = 8.4 m of travel until standstill (explicit Euler, as F_ego)
    assert np.linalg.norm(end - start) == pytest.approx(8.4, abs=1e-6)
    assert case.threat.blocks_forever and case.ego_v0 == 8.0
    assert np.linalg.norm(start - geo.path.at_arc_length(np.array([case.ego_s0]))[0][0]) == pytest.approx(
        12.0 + 4.8, abs=1e-6
    )


def test_families_where_they_apply():
    scenario = load_scenario(resolve_config(SCENARIO))
    fams = {}
    for task in scenario.task_names:
        cases = suite_cases(TaskContext(scenario, task), pregenerated_paths(scenario, task))
        fams[task] = {c.family for c in cases}
        # the crossing family's cross traffic runs its red light: its group is red in the case's lights
        for c in cases:
            if c.family == "crossing":
                r = scenario.routes[c.params["route"]]
                assert c.lights[scenario.signal_group_of(r.from_arm, "straight")] == "red"
                assert c.lights[TaskContext(scenario, task).signal_group] == "green"
    assert "CCFtap" in fams["left"] and "CCFtap" not in fams["straight"] | fams["right"]
    assert all({"CCRs", "CCRm", "CCRb", "cut-in", "degraded"} <= f for f in fams.values())


def test_degraded_inputs_feed_what_the_node_would_pass_on(left):
    ctx, paths, geo = left
    base = standing_case(geo, 60.0, 20.0, 4.0)
    moving = base.threat.states.copy()
    moving[:, 1] += np.arange(len(moving)) * 0.5  # a threat that moves, so that its age shows
    seen = []

    class Recorder:  # records what reaches the controller
        def reset(self):
            pass

        def step(self, ego, vehicles, lights):
            seen.append((np.array(ego), vehicles, dict(lights)))

    for kind in ("nan_speed", "missing", "dropped", "late"):
        case = replace(base, threat=Threat(moving, geo.route, False), degradation=kind)
        traffic, wrapper = ScriptedTraffic(case), DegradedInputs(Recorder(), case)
        wrapper.reset()
        seen.clear()
        for k in range(8):
            wrapper.step(np.array([0.0, float(k), 0, 0, 0, 0]), traffic.vehicles(), traffic.light_states())
            traffic.step()
        if kind == "nan_speed":
            assert all(np.isnan(v.speed[0]) and np.isfinite(v.x[0]) for _, v, _ in seen)
        elif kind == "missing":
            assert [len(v.x) for _, v, _ in seen] == [1, 1, 1, 0, 1, 1, 1, 0]
        elif kind == "dropped":  # cycle 3 and 7 see cycle 2's and 6's ego and vehicles again
            assert [e[1] for e, _, _ in seen] == [0, 1, 2, 2, 4, 5, 6, 6]
            assert seen[3][1].y[0] == seen[2][1].y[0]
        else:
            assert [v.y[0] for _, v, _ in seen] == pytest.approx([moving[max(k - LATE_STEPS, 0), 1] for k in range(8)])


def test_family_stats_by_hand():
    def rec(**kw):
        return {
            "avoidable": True,
            "collision": False,
            "success": True,
            "stuck": False,
            "outcome": "passed",
            "impact_speed_mps": None,
            "time_lost_s": 1.0,
            **kw,
        }

    s = family_stats(
        [
            rec(),
            rec(collision=True, success=False, outcome="collision", impact_speed_mps=3.0, time_lost_s=None),
            rec(
                avoidable=False,
                collision=True,
                success=False,
                outcome="collision",
                impact_speed_mps=5.0,
                time_lost_s=None,
            ),
            rec(
                avoidable=False,
                collision=True,
                success=False,
                outcome="collision",
                impact_speed_mps=7.0,
                time_lost_s=None,
            ),
            rec(stuck=True, success=False, outcome="timeout", time_lost_s=None),
        ]
    )
    assert (
        s["cases"],
        s["avoidable"],
        s["collisions"],
        s["collisions_avoidable"],
        s["collisions_unavoidable"],
        s["success"],
        s["stuck"],
    ) == (5, 3, 3, 1, 2, 1, 1)
    assert s["impact_speed_unavoidable_mps"] == {"n": 2, "mean": 6.0, "max": 7.0}
    assert s["outcomes"] == {"collision": 3, "passed": 1, "timeout": 1}
    assert s["time_lost_s"]["n"] == 1


def test_summary_counts_on_a_tiny_grid_with_the_shipped_left_model(tmp_path):
    grid = replace(
        FULL_GRID, ego_speeds_mps=(8.0,), ccrs_places=("before_stop_line",), ccrs_gaps_m=(5.0, 20.0), steps=200
    )
    summary = safety(["left"], tmp_path, "idc", families=("CCRs",), progress=False, grid=grid)
    records = [json.loads(x) for x in (tmp_path / "cases.jsonl").read_text().splitlines()]
    cases = [r for r in records if r["family"] == "CCRs"]
    s = summary["per_task"]["left"]["CCRs"]
    assert summary["cases"] == 2 and summary["baselines"] == 2 and len(records) == 4
    assert s["cases"] == 2 and s["avoidable"] == 1  # 5 m at 8 m/s doomed, 20 m not
    assert s["collisions_avoidable"] == sum(r["collision"] for r in cases if r["avoidable"])
    assert s["collisions_unavoidable"] == sum(r["collision"] for r in cases if not r["avoidable"])
    assert s["success"] == sum(r["outcome"] in ("passed", "stopped") for r in cases)
    assert sum(s["outcomes"].values()) == 2
    doomed = next(r for r in cases if r["params"]["gap_m"] == 5.0)
    if doomed["collision"]:
        assert doomed["impact_speed_mps"] > 0.0 and s["impact_speed_unavoidable_mps"]["n"] == 1
    assert all(r["outcome"] == "passed" for r in records if r["family"] == "baseline")  # nothing in the way
    assert summary["per_family"]["CCRs"] == s and summary["overall"]["cases"] == 2
    md = (tmp_path / "summary.md").read_text()
    assert "| left | CCRs | 2 | 1 |" in md
    assert s["avoidable_once_seen"] == 1 and s["collisions_avoidable_once_seen"] == s["collisions_avoidable"]
    assert (tmp_path / "CCRs.png").stat().st_size > 1000


def test_cli_help_names_the_options(capsys):
    from idc_training.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["safety", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--task", "--out", "--controller", "--quick", "--sumo-check", "idc-noshield"):
        assert option in out
    with pytest.raises(SystemExit):
        build_parser().parse_args(["safety", "--out", "x", "--controller", "sac"])  # not offered
    args = build_parser().parse_args(["safety", "--out", "x", "--checkpoint", "config/models/left.pt"])
    with pytest.raises(SystemExit, match="one task's model"):
        args.func(args)  # one checkpoint cannot drive every task


def test_a_left_turner_held_by_the_yield_wall_is_not_steered_around_it_into_the_oncoming_lane():
    """CCFtap: ego at 4 m/s 12 m before the crossing, an oncoming car at 4 m/s arriving with it. The wall holds
    the ego; the shield must brake behind it, not swerve past the one wall point into the oncoming lane (where
    the ego once stopped 1.8 m from the lane's centre and was hit)."""
    from idc_training.evaluate import make_controller
    from idc_training.safety import ScriptedEnv, build_cases, default_tracker_params, run_case
    from idc_training.safety_cases import SuiteGrid

    grid = replace(
        SuiteGrid(), ego_speeds_mps=(4.0,), tap_speeds_mps=(4.0,), tap_offsets_s=(0.0,), conflict_gaps_m=(12.0,)
    )
    cases, _ = build_cases(SCENARIO, ["left"], grid, families=("CCFtap",))
    case = next(c for c in cases if c.degradation == "none")
    scenario = load_scenario(resolve_config(SCENARIO))
    controller = make_controller("idc", scenario, "left", None, default_tracker_params())
    assert case.params["gap_m"] == 12.0 and case.params["offset_s"] == 0.0
    rec = run_case(ScriptedEnv(controller.ctx, pregenerated_paths(scenario, "left")), controller, case)
    assert not rec["collision"], rec
    assert rec["min_circle_distance_m"] >= 2.5


def test_the_ego_does_not_drive_alongside_a_car_that_merges_into_its_lane():
    """Cut-in: a car at 1 m/s, 6 m ahead in the next lane, changes into the ego's lane over 12 s; the ego at
    2 m/s. Beside the car at the horizon's end, the car was taken for a follower, the ego drew level with it and
    was hit on its side; it must stay behind it."""
    from idc_training.evaluate import make_controller
    from idc_training.safety import ScriptedEnv, build_cases, default_tracker_params, run_case
    from idc_training.safety_cases import SuiteGrid

    grid = replace(SuiteGrid(), ego_speeds_mps=(2.0,), cutin_speed_deltas_mps=(-2.0,), cutin_gaps_m=(6.0,))
    cases, _ = build_cases(SCENARIO, ["left"], grid, families=("cut-in",))
    case = next(c for c in cases if c.degradation == "none")
    scenario = load_scenario(resolve_config(SCENARIO))
    controller = make_controller("idc", scenario, "left", None, default_tracker_params())
    assert case.meta["lane_change_s"] > 10.0
    rec = run_case(ScriptedEnv(controller.ctx, pregenerated_paths(scenario, "left")), controller, case)
    assert not rec["collision"], rec


def test_a_cut_in_is_a_motion_a_car_can_drive(left):
    """The cut-in's threat reports the speed of its motion (the lateral part with it), and a slow car's lane
    change is as long as its turning circle demands: no car at 1 m/s moves 3.5 m sideways in 2 s."""
    ctx, paths, geo = left
    p = ctx.vehicle
    r_min = p.wheelbase / np.tan(p.delta_max)
    cuts = [c for c in suite_cases(ctx, paths, families=("cut-in",))]
    assert cuts
    for c in cuts:
        xy, v, phi = c.threat.states[:, :2], c.threat.states[:, 2], c.threat.states[:, 3]
        motion = np.hypot(*np.diff(xy, axis=0).T) / DT
        n = int(np.argmax(motion < 0.5)) if np.any(motion < 0.5) else len(motion)  # it reached the path's end
        n -= 2  # ... and the steps into it
        mid = 0.5 * (motion[: n - 1] + motion[1:n])
        np.testing.assert_allclose(v[1:n], mid, rtol=0.02, atol=0.02, err_msg=c.name)
        turn = np.abs(np.diff(np.unwrap(phi)))[:n] / (motion[:n] * DT)  # curvature of the motion [1/m]
        assert turn.max() <= 1.05 / r_min, (c.name, 1.0 / turn.max())
    slow = min(cuts, key=lambda c: c.threat.states[0, 2])
    assert slow.meta["lane_change_s"] > 2.0 * min(c.meta["lane_change_s"] for c in cuts)
