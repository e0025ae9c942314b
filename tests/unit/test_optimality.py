"""Exp. 1 on the same states (idc_training.optimality): the training OCP solved by Ipopt, the actor's rollout as GEP
computes it, the summary's numbers and the command end to end."""

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from idc_control.checkpoint import read_meta
from idc_control.situation import VehicleArrays, build_situation
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.cli import main
from idc_training.optimality import (
    FAR_M,
    StateComparer,
    actor_rollout,
    realized_accel,
    stack_situations,
    task_summary,
    trained_ocp,
)


@pytest.fixture(scope="module")
def crossroad():
    return load_scenario(resolve_config("crossroad"))


@pytest.fixture(scope="module")
def left(crossroad):
    return StateComparer(crossroad, "left", "config/models/left.pt")


def _on_path(path, s, speed):
    xy, h, _ = path.at_arc_length(np.array([s]))
    return np.array([xy[0, 0], xy[0, 1], speed, 0.0, h[0], 0.0])


def _lights(cmp, state="green"):
    return {cmp.ctx.signal_group: state}


def test_trained_ocp_reads_the_checkpoints_training_config():
    left = trained_ocp(read_meta("config/models/left.pt"))
    assert left.horizon == 30 and left.own_route_decel_mps2 == 2.5 and left.weights.w_alat == 0.02
    assert left.weights.w_phi == 30.0 and left.constraints.speed_limit_mps == 9.0 and left.rho == 300.0
    # trained before lateral-acceleration weights and braking leaders existed: the paper's model, not today's preset
    right = trained_ocp(read_meta("config/models/right.pt"))
    assert right.weights.w_alat == 0.0 and right.own_route_decel_mps2 == 0.0 and right.horizon == 30
    with pytest.raises(ValueError, match="no training config"):
        trained_ocp({"hidden": [256, 256]})
    with pytest.raises(ValueError, match="horizon"):
        trained_ocp({"training": {"horizon": 0}})


def test_on_the_path_at_its_speed_with_nobody_the_optimum_is_to_do_nothing(left):
    ego = _on_path(left.paths[0], 10.0, float(left.paths[0].speed[0]))  # lead-in: straight, 8 m/s
    sit = build_situation(left.ctx, ego, VehicleArrays.empty(), _lights(left), left.arrays, path_index=0)
    res = left.mpc.solve(sit)
    assert res.success and not res.slack_used
    assert abs(res.u0[0]) < 1e-4 and abs(res.u0[1]) < 1e-3
    assert res.tracking_cost < 1e-6
    # the first action fixed: doing nothing costs nothing more, a steering pulse at least its own stage cost
    assert left.mpc.solve_with_first(sit, np.zeros(2)).cost == pytest.approx(res.cost, abs=1e-6)
    pulse = left.mpc.solve_with_first(sit, np.array([0.2, 0.0]))
    np.testing.assert_allclose(pulse.u0, [0.2, 0.0], atol=1e-7)
    assert pulse.cost > res.cost + left.ocp.weights.w_delta * 0.2**2


def _leader_state(cmp, crossroad, gap_m=20.0, speed=6.0):
    path = cmp.paths[0]
    ego = _on_path(path, 5.0, 8.0)
    lead = _on_path(path, 5.0 + gap_m, speed)
    veh = VehicleArrays(
        np.array([lead[0]]),
        np.array([lead[1]]),
        np.array([lead[4]]),
        np.array([speed]),
        np.array([crossroad.routes[cmp.ctx.route.code].index]),
    )
    return ego, veh


def test_ipopt_cost_is_gep_cost_of_its_own_trajectory(left, crossroad):
    """Roll GEP's model (SystemModel: the others braking as in training) with Ipopt's controls: the same states,
    the same cost, no penalty where the OCP used no slack."""
    ego, veh = _leader_state(left, crossroad)
    sit = build_situation(left.ctx, ego, veh, _lights(left), left.arrays, path_index=0)
    res = left.mpc.solve(sit)
    assert res.success and not res.slack_used and res.u0[1] < -0.5  # it brakes for the braking leader
    model, s = left.mpc.model, stack_situations([sit])
    cost = pen = 0.0
    xs = [s.ego[0]]
    for u in res.u_seq:
        t = model.terms(s, u[None])
        cost, pen = cost + float(t.cost[0]), pen + float(t.veh_penalty[0] + t.road_penalty[0])
        s = model.step(s, u[None])
        xs.append(s.ego[0])
    np.testing.assert_allclose(np.array(xs), res.x_seq, atol=1e-6)
    assert cost == pytest.approx(res.tracking_cost, rel=1e-3)
    assert pen < 1e-6


def test_the_ocp_predicts_the_others_as_gep_and_frees_the_last_step(left, crossroad):
    ego, veh = _leader_state(left, crossroad, speed=6.0)
    sit = build_situation(left.ctx, ego, veh, _lights(left), left.arrays, path_index=0)
    slot = left.ctx.own_route_slots.start
    pred = left.mpc.model_prediction(sit)
    T = left.ocp.horizon
    np.testing.assert_allclose(pred[:, slot, 2], np.maximum(6.0 - 2.5 * 0.1 * np.arange(T + 1), 0.0), atol=1e-9)
    constrained = left.mpc.predict_others(sit)
    np.testing.assert_array_equal(constrained[:-1], pred[:-1])
    assert np.all(constrained[-1, :, :2] == FAR_M)
    assert not left.mpc._road_flags(np.tile(ego, (T, 1)))[:, -1].any()


def test_numpy_rollout_is_gep_rollout(left, crossroad):
    """actor_rollout (numpy) against GEPLearner.rollout (torch, what training regresses the critic on)."""
    from idc_planning.settings import from_mapping
    from idc_training.config import TrainConfig
    from idc_training.gep import GEPLearner

    meta = left.policy.meta
    cfg = replace(from_mapping(TrainConfig, meta["training"]), compile=False, actor_precision="float32")
    learner = GEPLearner(left.ctx, left.paths, cfg)
    learner.actor.load_state_dict(left.policy.actor.state_dict())
    ego, veh = _leader_state(left, crossroad, gap_m=15.0, speed=3.0)
    sits = [build_situation(left.ctx, ego, veh, _lights(left), left.arrays, path_index=k) for k in range(3)]
    batch = stack_situations(sits)
    roll = actor_rollout(left.mpc.model, left.ctx, left.arrays, left.policy.actor_np, left.scaling, batch, cfg.horizon)
    with torch.no_grad():
        _, j_cost, j_pen = learner.rollout(learner.to_torch(batch))
    np.testing.assert_allclose(roll.cost, j_cost.numpy(), rtol=1e-3)
    np.testing.assert_allclose(roll.penalty, j_pen.numpy(), rtol=1e-3, atol=1e-4)
    assert roll.x_seq.shape == (3, cfg.horizon + 1, 6)


def test_compare_uses_the_trackers_values_and_action(left, crossroad):
    from idc_control.tracker import Tracker, TrackerSettings

    ego, veh = _leader_state(left, crossroad, gap_m=20.0, speed=2.0)
    r = left.compare(ego, veh, _lights(left))
    tracker = Tracker(left.ctx, left.policy, TrackerSettings(shield_enabled=False, hold_missing_s=0.0))
    tracker.set_candidates(left.paths)
    d = tracker.step(ego, veh, _lights(left))
    np.testing.assert_allclose(r["critic"], d.values, rtol=1e-5)
    np.testing.assert_allclose(r["actor_u0"][d.chosen], d.raw_action, atol=1e-5)  # float32 observer
    assert r["critic_pick"] == d.chosen
    assert all(r["mpc_success"]) and r["mpc_pick"] == int(np.argmin(r["mpc_cost"]))
    assert r["first_action_regret"] >= -1e-6  # Q*(x, u_actor) >= V*(x)
    # the actor's own trajectory is one start: the optimum is never worse than its rollout where that is feasible
    for k in range(3):
        if r["rollout_penalty"][k] == 0.0:
            assert r["mpc_cost"][k] <= r["rollout_cost"][k] + 1e-6


def _result(critic, mpc, actor, mpc_u, ego_speed=5.0, source="idc"):
    K = len(critic)
    mpc = np.asarray(mpc, float)
    srt = np.sort(mpc)
    return {
        "paths": [f"p{k}" for k in range(K)],
        "ego": [0, 0, ego_speed, 0, 0, 0],
        "nearest_m": 10.0,
        "source": source,
        "mpc_cost": mpc.tolist(),
        "mpc_tracking": mpc.tolist(),
        "mpc_success": [True] * K,
        "mpc_slack_m": [0.0] * K,
        "mpc_u0": mpc_u,
        "actor_u0": actor,
        "mpc_solve_s": [0.1] * K,
        "critic": list(critic),
        "rollout_cost": list(critic),
        "rollout_penalty": [0.0] * K,
        "mpc_pick": int(np.argmin(mpc)),
        "critic_pick": int(np.argmin(critic)),
        "mpc_gap": float(srt[1] - srt[0]),
    }


def test_summary_counts_agreement_only_on_clear_decisions():
    u0 = [[0.0, 0.0], [0.0, 0.0]]
    results = [
        _result([1.0, 2.0], [1.1, 2.2], [[0.1, 0.3], [0.1, 0.3]], u0),  # clear, agree
        _result([2.0, 1.0], [1.0, 2.0], [[0.1, 0.3], [0.1, 0.3]], u0),  # clear, disagree
        _result([2.0, 1.0], [1.0, 1.05], [[0.1, 0.3], [0.1, 0.3]], u0),  # within the hysteresis: not counted
    ]
    s = task_summary(results, hysteresis=0.1)
    assert s["clear_states"] == 2 and s["path_agreement"] == 0.5
    assert s["path_agreement_all"] == pytest.approx(1 / 3)
    assert s["states_gap_1"] == 1 and s["path_agreement_gap_1"] == 1.0  # only the first: gap 1.1
    assert s["states_gap_10"] == 0 and math.isnan(s["path_agreement_gap_10"])
    assert s["rms_steer_rad"] == pytest.approx(0.1) and s["rms_accel_mps2"] == pytest.approx(0.3)
    j = np.array([1.1, 2.2, 1, 2, 1, 1.05])
    rel = np.abs(np.array([1, 2, 2, 1, 2, 1]) - j) / j
    assert s["median_rel_error"] == pytest.approx(float(np.median(rel)))
    assert -1.0 <= s["spearman"] <= 1.0


def test_realized_acceleration_stops_at_standstill():
    ego = np.array([[0, 0, 0.0, 0, 0, 0], [0, 0, 0.1, 0, 0, 0], [0, 0, 5.0, 0, 0, 0]])
    np.testing.assert_allclose(realized_accel(np.array([-3.0, -3.0, -3.0]), ego), [0.0, -1.0, -3.0])


def test_command_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    out = tmp_path / "opt"
    assert (
        main(
            [
                "experiment",
                "optimality",
                "--task",
                "right",
                "--states",
                "4",
                "--episodes",
                "1",
                "--max-steps",
                "15",
                "--seed",
                "3",
                "--trace-steps",
                "10",
                "--trace-every",
                "5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    t = summary["tasks"]["right"]
    assert t["states"] == 4 and t["pairs"] == 4 * len(json.loads((out / "states.json").read_text())[0]["paths"])
    assert set(t["by_source"]) == {"idc", "rule"} and t["by_source"]["idc"]["states"] == 2
    assert set(t["goals"]) == {"path_agreement", "rms_steer_rad", "rms_accel_mps2", "spearman", "median_rel_error"}
    assert t["ocp"]["horizon"] == 30 and "optimality" in summary["meta"]["command"]
    with (out / "pairs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == t["pairs"] and {r["source"] for r in rows} == {"idc", "rule"}
    assert all(math.isfinite(float(r["mpc_cost"])) for r in rows)
    assert all(int(r["step"]) < 15 for r in rows)
    for name in t["figures"] + [t["trace"]["figure"]]:
        assert (out / name).stat().st_size > 10_000
    trace = json.loads((out / "right_trace.json").read_text())  # IDC's episode 0, steps 0 and 5, as it drove them
    assert [(r["source"], r["episode"], r["step"]) for r in trace] == [("idc", 0, 0), ("idc", 0, 5)]
    assert all(0 <= r["tracker_chosen"] < len(r["paths"]) and len(r["tracker_action"]) == 2 for r in trace)
    assert t["trace"]["states"] == 2
    assert (out / "table.md").read_text().startswith("| | right |")


def test_command_refuses_a_checkpoint_for_several_tasks_and_unknown_tasks(tmp_path, capsys):
    assert (
        main(
            [
                "experiment",
                "optimality",
                "--task",
                "left,right",
                "--checkpoint",
                "config/models/left.pt",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "one task" in capsys.readouterr().err
    assert main(["experiment", "optimality", "--task", "uturn", "--out", str(tmp_path)]) == 2
    assert "uturn" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
