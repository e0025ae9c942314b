"""A closed-loop tracker episode in SUMO reaches an outcome and its pictures are drawn."""

import numpy as np
import torch

from idc_control.checkpoint import Policy
from idc_control.networks import Actor, Critic, NumpyMLP
from idc_control.situation import TaskContext
from idc_control.tracker import Tracker
from idc_control.vehicle import ActionScaling, VehicleParams
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.config import EnvSettings
from idc_training.env import SamplingEnv
from idc_training.episode import run_episode
from idc_bridge.report import animate_episode, plot_episode


def test_tracker_episode_in_sumo_with_plots(tmp_path):
    sc = load_scenario(resolve_config("crossroad"))
    ctx = TaskContext(sc, "right")
    torch.manual_seed(0)
    actor, critic = Actor(ctx.layout.dim, (32, 32)), Critic(ctx.layout.dim, (32, 32))
    s = ActionScaling.from_vehicle(VehicleParams())
    policy = Policy(
        actor,
        critic,
        NumpyMLP(actor.net, "tanh"),
        NumpyMLP(critic.net, "softplus"),
        {"action_scale": list(s.scale), "action_offset": list(s.offset)},
    )
    tracker = Tracker(ctx, policy)
    paths = pregenerated_paths(sc, "right")
    env = SamplingEnv(
        ctx, paths, EnvSettings(warm_up_s=20.0, max_episode_steps=60), seed=2, cache_dir=str(tmp_path / "cache")
    )
    try:
        log = run_episode(env, tracker, record_vehicles=True)
    finally:
        env.close()
    assert log.outcome in {"passed", "collision", "off_road", "red_light", "timeout"}
    assert len(log.t) == log.steps and 1 <= log.steps <= 60
    cmd = np.asarray(log.command)
    assert np.all(np.isfinite(cmd)) and np.all(np.abs(cmd[:, 0]) <= 0.4) and np.all(cmd[:, 1] >= -3.0)
    summ = log.summary()
    for k in ("passed", "time_to_pass_s", "collisions", "red_light_violations", "tracker_ms_p99", "comfort_index"):
        assert k in summ
    assert plot_episode(log, tmp_path / "e.png").stat().st_size > 10_000
    log.t, log.ego = log.t[:6], log.ego[:6]  # a short animation is enough to test the drawing
    assert animate_episode(log, sc, paths, tmp_path / "e.gif").stat().st_size > 1_000


def test_evaluate_runs_episodes_in_worker_processes(tmp_path, monkeypatch):
    import json

    from idc_control.checkpoint import contract, save_checkpoint
    from idc_training.evaluate import evaluate

    sc = load_scenario(resolve_config("crossroad"))
    ctx = TaskContext(sc, "right")
    torch.manual_seed(1)
    ckpt = tmp_path / "right.pt"
    save_checkpoint(
        ckpt,
        Actor(ctx.layout.dim, (32, 32)),
        Critic(ctx.layout.dim, (32, 32)),
        contract(ctx, (32, 32), ActionScaling.from_vehicle(VehicleParams())),
    )
    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    s = evaluate(
        "crossroad",
        ["right"],
        "idc",
        episodes=2,
        seed=3,
        out=tmp_path / "ev",
        workers=2,
        checkpoint=str(ckpt),
        max_steps=25,
        progress=False,
        noise_level=3,
    )
    assert s["per_task"]["right"]["episodes"] == 2 and s["overall"]["episodes"] == 2
    # which model it drove (the test checkpoint records no training iteration or wall time)
    assert s["models"] == {"right": {"checkpoint": str(ckpt), "iteration": None, "wall_time_s": None}}
    lines = (tmp_path / "ev" / "episodes.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["episode"] for x in lines) == [0, 1]
    assert (tmp_path / "ev" / "table.md").read_text().startswith("| metric | right | overall |")

    # Paired episodes: one worker instead of two, or another controller, meets the same traffic and start in
    # each episode; with the same controller the episodes are the same, noise included.
    evaluate(
        "crossroad",
        ["right"],
        "idc",
        episodes=2,
        seed=3,
        out=tmp_path / "ev1",
        workers=1,
        checkpoint=str(ckpt),
        max_steps=25,
        progress=False,
        noise_level=3,
    )
    evaluate(
        "crossroad",
        ["right"],
        "rule",
        episodes=2,
        seed=3,
        out=tmp_path / "rule",
        workers=1,
        max_steps=25,
        progress=False,
        noise_level=3,
    )
    assert json.loads((tmp_path / "rule" / "summary.json").read_text())["models"] == {}  # no checkpoint
    two, one, rule = (
        [json.loads(x) for x in (tmp_path / d / "episodes.jsonl").read_text().splitlines()]
        for d in ("ev", "ev1", "rule")
    )
    timing = {"compute_ms", "tracker_ms_p50", "tracker_ms_p99"}
    assert [{k: v for k, v in r.items() if k not in timing} for r in one] == [
        {k: v for k, v in r.items() if k not in timing} for r in two
    ]
    assert [r["start"] for r in rule] == [r["start"] for r in one]
    assert one[0]["start"] != one[1]["start"]  # and each episode its own
    for r in two:  # the actor's own action is kept beside the command the shield let through
        assert len(r["raw_steering"]) == len(r["raw_accel"]) == len(r["steering"]) == r["steps"]
        safe = [s == "pass" for s in r["shield"]]
        # where the shield passed it, the command is the actor's, or less where the governor capped it
        assert all(b <= a + 1e-9 for a, b, ok in zip(r["raw_accel"], r["a_lon"], safe) if ok)
        assert any(ok and np.isclose(a, b) for a, b, ok in zip(r["raw_accel"], r["a_lon"], safe))


def test_no_episode_starts_doomed_to_enter_on_red(tmp_path):
    from idc_control.right_of_way import red_wall_active

    sc = load_scenario(resolve_config("crossroad"))
    ctx = TaskContext(sc, "straight")
    env = SamplingEnv(
        ctx,
        pregenerated_paths(sc, "straight"),
        EnvSettings(warm_up_s=0.0, max_episode_steps=60),
        seed=3,
        cache_dir=str(tmp_path / "cache"),
    )
    try:
        while env.sim.light_states()[ctx.signal_group] != "red":
            env.sim.step()
        lane = ctx.entry_lane
        centre = lane.end - lane.direction * 8.0  # centre 8 m before the stop line: front bumper 5.6 m
        fast = np.array([centre[0], centre[1], 8.0, 0.0, lane.heading, 0.0])
        assert red_wall_active(ctx, fast, "red") and not red_wall_active(ctx, fast, "yellow")
        v0 = env._stoppable_speed(fast)
        assert v0 < 8.0 and v0 * v0 / (2 * 3.0) <= 5.6
        for _ in range(20):  # and every start the env draws at red can stop before the line
            env.reset()
            if env.sim.light_states()[ctx.signal_group] == "red" and red_wall_active(ctx, env.ego, "red"):
                assert red_wall_active(ctx, env.ego, "yellow"), env.ego
            env.end_episode()
            for _ in range(13):
                env.sim.step()
    finally:
        env.close()
