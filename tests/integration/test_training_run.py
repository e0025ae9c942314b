"""Training runs end to end with real SUMO: episodes, resume, checkpoint contract, torchrun data parallel."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from idc_control.checkpoint import load_policy
from idc_control.situation import TaskContext
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.config import EnvSettings, make_config
from idc_training.env import SamplingEnv, summarize
from idc_training.train import read_state, train

TINY = {
    "batch_size": 32,
    "horizon": 5,
    "compile": False,
    "initial_env_steps": 100,
    "eval_every": 10,
    "eval_episodes": 1,
    "threads": 1,
    "checkpoint_every_s": 1000.0,
    "env": {"warm_up_s": 10.0},
}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(resolve_config("crossroad"))


def test_sampling_episodes_start_clear_and_end_with_an_outcome(scenario, tmp_path):
    ctx = TaskContext(scenario, "left")
    paths = pregenerated_paths(scenario, "left")
    env = SamplingEnv(ctx, paths, EnvSettings(warm_up_s=60.0), seed=3, cache_dir=str(tmp_path))
    try:
        starts = []
        env.reset()
        for _ in range(5):
            sit = env.observe()
            veh = env.sim.vehicles()
            d = np.hypot(veh.x - env.ego[0], veh.y - env.ego[1])
            starts.append(d.min() if len(d) else np.inf)
            env.end_episode()
            env.reset()
        assert min(starts) > 2.5  # nobody starts overlapping the ego
        assert sit.others.shape == (ctx.layout.n_slots, 4)
        brake = lambda obs: np.array([0.0, -1.0])  # noqa: E731  full braking: never passes, never hits
        res = env.run(brake, n_episodes=1)
        assert res[0].outcome in {"timeout", "collision"}
        go = lambda obs: np.array([0.0, 1.0])  # noqa: E731  full throttle straight: leaves the lane or hits
        res = env.run(go, n_episodes=3)
        assert all(r.outcome in {"collision", "off_road", "red_light", "passed"} for r in res)
        s = summarize(res)
        assert (
            s["episodes"] == 3
            and abs(sum(s[k] for k in s if k.endswith("_rate") and k != "success_rate") + s["success_rate"] - 1.0)
            < 1e-9
        )
    finally:
        env.close()


def test_junction_starts_lie_between_stop_and_exit_line_on_green(scenario, tmp_path):
    ctx = TaskContext(scenario, "left")
    paths = pregenerated_paths(scenario, "left")
    env = SamplingEnv(
        ctx, paths, EnvSettings(warm_up_s=10.0, start_in_junction_fraction=1.0), seed=4, cache_dir=str(tmp_path)
    )
    try:
        inside = before = 0
        for _ in range(12):
            green = env.sim.light_states().get(ctx.signal_group) == "green"
            env.reset()
            if green:
                assert scenario.in_junction(env.ego[:2]), env.ego
                inside += 1
            else:  # red or yellow: a start in the box would face crossing traffic with its green
                assert not scenario.in_junction(env.ego[:2])
                before += 1
            veh = env.sim.vehicles()
            assert not len(veh) or np.hypot(veh.x - env.ego[0], veh.y - env.ego[1]).min() > 2.5
            env.end_episode()
            env.sim.warm_up(3.0)
        assert inside > 0
    finally:
        env.close()


def test_junction_starts_at_yellow_and_red_when_configured(scenario, tmp_path):
    """The states of a left turn that went at the end of its green: in the box while the crossing phase starts."""
    ctx = TaskContext(scenario, "left")
    env = SamplingEnv(
        ctx,
        pregenerated_paths(scenario, "left"),
        EnvSettings(warm_up_s=10.0, start_in_junction_fraction=1.0, start_in_junction_lights=("yellow", "red")),
        seed=4,
        cache_dir=str(tmp_path),
    )
    try:
        seen = {True: 0, False: 0}
        for _ in range(12):
            green = env.sim.light_states().get(ctx.signal_group) == "green"
            env.reset()
            assert bool(scenario.in_junction(env.ego[:2])) == (not green), (green, env.ego)
            seen[green] += 1
            veh = env.sim.vehicles()
            assert not len(veh) or np.hypot(veh.x - env.ego[0], veh.y - env.ego[1]).min() > 2.5
            env.end_episode()
            env.sim.warm_up(3.0)
        assert seen[False] > 0
    finally:
        env.close()


def test_train_then_resume_continues_the_same_run(scenario, tmp_path):
    cfg = make_config("quick", {**TINY, "iterations": 20})
    first = train(scenario, "left", cfg, tmp_path, seed=1, progress=False)
    assert first["iterations"] == 20
    state = read_state(tmp_path / "state.pt")
    saved_actor = {k: v.clone() for k, v in state["learner"]["actor"].items()}
    assert state["learner"]["iteration"] == 20 and state["buffer"]["size"] >= 100
    policy = load_policy(tmp_path / "model.pt", TaskContext(scenario, "left", cfg.encoder))
    for k, v in policy.actor.state_dict().items():
        torch.testing.assert_close(v, saved_actor[k])

    cfg2 = make_config("quick", {**TINY, "iterations": 40})
    second = train(scenario, "left", cfg2, tmp_path, seed=1, resume=True, progress=False)
    assert second["iterations"] == 40
    its = [json.loads(x)["iteration"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert its == [20, 40]  # logged every 20 iterations, continuing the count
    st2 = read_state(tmp_path / "state.pt")
    assert st2["buffer"]["size"] > state["buffer"]["size"]  # the buffer was restored and grown
    assert st2["learner"]["sched_actor"]["last_epoch"] == 40  # learning-rate decay continued
    assert (tmp_path / "tb").is_dir() and (tmp_path / "eval.jsonl").read_text().count("\n") >= 4
    with pytest.raises(ValueError, match="task left"):
        train(scenario, "right", cfg2, tmp_path, resume=True, progress=False)


@pytest.mark.slow
def test_torchrun_two_processes_keep_identical_weights(tmp_path):
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(json.dumps({**TINY, "eval_episodes": 0}))
    env = dict(os.environ, IDC_CACHE_DIR=str(tmp_path / "cache"))
    r = subprocess.run(
        [
            torchrun,
            "--nproc-per-node",
            "2",
            "--master-port",
            "29517",
            "-m",
            "idc_training",
            "train",
            "--task",
            "left",
            "--out",
            str(tmp_path / "run"),
            "--iterations",
            "10",
            "--config",
            str(cfg),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    rank0 = json.loads((tmp_path / "run" / "summary.json").read_text())
    rank1 = json.loads((tmp_path / "run" / "rank1.json").read_text())
    assert rank0["world_size"] == 2 and rank0["iterations"] == rank1["iterations"] == 10
    assert rank0["actor_checksum"] == pytest.approx(rank1["actor_checksum"], rel=0, abs=1e-9)


def test_training_continues_from_a_shipped_checkpoint(scenario, tmp_path):
    cfg = make_config("quick", {**TINY, "iterations": 10, "eval_episodes": 0})
    train(scenario, "left", cfg, tmp_path / "a", seed=1, progress=False)
    cfg2 = make_config("quick", {**TINY, "iterations": 20, "eval_episodes": 0, "snapshot_every": 5})
    s = train(scenario, "left", cfg2, tmp_path / "b", seed=2, progress=False, init_from=tmp_path / "a" / "model.pt")
    assert s["iterations"] == 20  # 10 carried over + 10 new
    st = read_state(tmp_path / "b" / "state.pt")
    assert st["learner"]["iteration"] == 20 and st["learner"]["sched_actor"]["last_epoch"] == 20
    snaps = sorted(p.name for p in (tmp_path / "b" / "snapshots").iterdir())
    assert snaps == ["model_000015.pt", "model_000020.pt"]  # numbered by the run's own iteration count
    ctx = TaskContext(scenario, "left", cfg2.encoder)
    first, last = (load_policy(tmp_path / "b" / "snapshots" / n, ctx) for n in snaps)
    for k, v in last.actor.state_dict().items():
        torch.testing.assert_close(v, st["learner"]["actor"][k])
    assert any(not torch.equal(v, last.actor.state_dict()[k]) for k, v in first.actor.state_dict().items())


def test_imitation_of_the_mpc_gives_a_checkpoint_the_tracker_runs(scenario, tmp_path):
    from idc_control.tracker import load_tracker
    from idc_training.imitate import ImitationSettings, imitate

    s = imitate(
        "crossroad", "left", tmp_path, ImitationSettings(states=8, epochs=2, hidden=(32, 32)), seed=5, progress=False
    )
    assert s["states"] == 8
    data = np.load(tmp_path / "data.npz")
    ctx = TaskContext(scenario, "left")
    assert data["obs"].shape == (8, 3, ctx.layout.dim) and data["action"].shape == (8, 2)
    assert np.all(np.abs(data["action"]) <= 1.0) and set(data["chosen"]) <= {0, 1, 2}
    tracker = load_tracker(tmp_path / "model.pt", scenario, "left")
    tracker.set_candidates(pregenerated_paths(scenario, "left"))
    # a second round fits the earlier data too
    s2 = imitate(
        "crossroad",
        "left",
        tmp_path / "r2",
        ImitationSettings(states=4, epochs=1, hidden=(32, 32)),
        seed=6,
        policy=str(tmp_path / "model.pt"),
        data_files=(str(tmp_path / "data.npz"),),
        progress=False,
    )
    assert s2["states"] == 12 and s2["new_states"] == 4


def test_sigterm_stops_training_with_a_checkpoint(tmp_path):
    """A scheduler's (or a closing session's) SIGTERM ends the run after the current iteration, with a
    checkpoint that --resume continues: no minutes lost since the last periodic one."""
    import signal
    import time

    import yaml

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "eval_episodes": 0}))
    out = tmp_path / "run"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "idc_training",
            "train",
            "--task",
            "left",
            "--out",
            str(out),
            "--config",
            str(cfg),
            "--iterations",
            "1000000",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and p.poll() is None:
            metrics = out / "metrics.jsonl"
            if metrics.exists() and metrics.read_text().count("\n") >= 2:
                break
            time.sleep(0.5)
        assert p.poll() is None, p.stderr.read()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=120) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    last_logged = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["iteration"]
    state = read_state(out / "state.pt")
    assert state["learner"]["iteration"] >= last_logged >= 40
