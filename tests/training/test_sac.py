"""SAC baseline (issue 6, Table IV's model-free RL row): reward, update, checkpoint, evaluation controller."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from idc_control.checkpoint import CheckpointError
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_planning.settings import SettingsError
from idc_training.cli import main
from idc_training.sac import TERMINAL, ReplayBuffer, SACController, SACLearner, make_settings, sparse_reward

torch.set_num_threads(1)
#: A run of a few hundred SUMO steps with small networks (seconds, one core).
TINY = {
    "hidden": [32, 32],
    "batch_size": 32,
    "start_steps": 100,
    "update_after": 100,
    "log_every": 50,
    "env": {"warm_up_s": 10.0, "max_episode_steps": 150},
}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(resolve_config("crossroad"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """``train-sac`` for 300 steps on the left turn; the run folder."""
    out = tmp_path_factory.mktemp("sac_run")
    cfg = out / "sac.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    assert (
        main(["train-sac", "--task", "left", "--out", str(out), "--steps", "300", "--seed", "3", "--config", str(cfg)])
        == 0
    )
    return out


# ----------------------------------------------------------------------------------------------- reward
def test_sparse_reward_is_the_papers():
    assert sparse_reward("passed") == 100.0
    for failure in ("collision", "off_road", "red_light"):
        assert sparse_reward(failure) == -100.0
    assert sparse_reward(None) == 0.0 and sparse_reward("timeout") == 0.0
    cost = make_settings({"step_cost": 0.1})
    assert sparse_reward(None, cost) == pytest.approx(-0.1)
    assert sparse_reward("passed", cost) == pytest.approx(99.9)
    assert "timeout" not in TERMINAL and set(TERMINAL) == {"passed", "collision", "off_road", "red_light"}
    with pytest.raises(ValueError, match="unknown outcome"):
        sparse_reward("teleported")


def test_settings_are_validated():
    with pytest.raises(SettingsError, match="gamma"):
        make_settings({"gamma": 1.5})
    with pytest.raises(SettingsError, match="no_such_key"):
        make_settings({"no_such_key": 1})
    s = make_settings({"env": {"warm_up_s": 5.0}})  # nested override keeps the other env keys
    assert s.env.warm_up_s == 5.0 and s.env.start_in_junction_fraction == 0.25


# ----------------------------------------------------------------------------------------------- update
def _fixed_batch(obs_dim: int, n: int = 64):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(n, obs_dim)
    for i in range(n):
        buf.add(
            rng.normal(size=obs_dim),
            rng.uniform(-1, 1, 2),
            [0.0, 100.0, -100.0][i % 3],
            rng.normal(size=obs_dim),
            i % 3 != 0,
        )
    return buf.sample(n, rng)


def test_one_update_lowers_the_critic_loss_and_moves_actor_and_temperature():
    learner = SACLearner(10, make_settings({"hidden": [64, 64], "critic_lr": 1e-3}), seed=0)
    batch = _fixed_batch(10)

    def loss() -> float:
        torch.manual_seed(1)  # the same next-action noise in the target
        return float(learner.critic_loss(batch).detach())

    before = loss()
    actor0 = [p.detach().clone() for p in learner.actor.parameters()]
    target0 = [p.detach().clone() for p in learner.critic_target.parameters()]
    alpha0 = learner.alpha
    m = learner.update(batch)
    assert np.isfinite(list(m.values())).all()
    assert loss() < before
    assert any(not torch.equal(a, b) for a, b in zip(actor0, learner.actor.parameters()))
    assert learner.alpha != alpha0
    # Polyak: the targets moved towards the critics by tau only
    moved = [(p.detach() - t).abs().max().item() for p, t in zip(learner.critic_target.parameters(), target0)]
    assert 0.0 < max(moved) < 1e-3


def test_actor_is_a_squashed_gaussian_and_its_numpy_mean_matches():
    learner = SACLearner(10, make_settings({"hidden": [32, 32]}), seed=0)
    obs = torch.randn(256, 10)
    a, logp = learner.actor(obs)
    assert a.shape == (256, 2) and logp.shape == (256,)
    assert (a.abs() < 1.0).all() and torch.isfinite(logp).all()
    det, _ = learner.actor(obs, deterministic=True)
    np.testing.assert_allclose(learner.actor.numpy_mean()(obs.numpy()), det.detach().numpy(), atol=1e-5)


# ----------------------------------------------------------------------------------------------- end to end
def test_training_run_writes_a_checkpoint_and_logs(trained):
    summary = json.loads((trained / "summary.json").read_text())
    assert summary["steps"] == 300 and summary["updates"] > 0 and summary["algorithm"] == "sac"
    assert (trained / "model.pt").stat().st_size < 5e6
    assert list((trained / "tb").iterdir())
    lines = (trained / "metrics.jsonl").read_text().splitlines()
    assert "loss_critic" in json.loads(lines[-1]) and "alpha" in json.loads(lines[-1])


def test_controller_drives_one_episode_through_evaluate(trained, tmp_path, scenario):
    c = SACController(trained / "model.pt", scenario, "left")
    from idc_planning.planner import pregenerated_paths

    c.set_candidates(pregenerated_paths(scenario, "left"))
    from idc_control.situation import VehicleArrays

    d = c.step(np.array([1.875, -40.0, 5.0, 0.0, np.pi / 2, 0.0]), VehicleArrays.empty(), {})
    assert d.shield_status == "disabled" and np.all(np.isfinite(d.command)) and 0 <= d.chosen < 3
    assert abs(d.command[0]) <= c.ctx.vehicle.delta_max and c.ctx.vehicle.a_min <= d.command[1] <= c.ctx.vehicle.a_max

    out = tmp_path / "eval"
    assert (
        main(
            [
                "evaluate",
                "--task",
                "left",
                "--controller",
                "sac",
                "--checkpoint",
                str(trained / "model.pt"),
                "--episodes",
                "1",
                "--seed",
                "11",
                "--workers",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "sac" and summary["overall"]["episodes"] == 1
    rec = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    assert set(rec["shield"]) == {"disabled"}


def test_mismatched_checkpoints_are_refused(trained, scenario, capsys):
    with pytest.raises(CheckpointError, match="task 'left'.*task 'straight'"):
        SACController(trained / "model.pt", scenario, "straight")
    with pytest.raises(CheckpointError, match="not a SAC checkpoint"):
        SACController(_idc_checkpoint(), scenario, "left")
    assert (
        main(
            [
                "evaluate",
                "--task",
                "straight",
                "--controller",
                "sac",
                "--checkpoint",
                str(trained / "model.pt"),
                "--episodes",
                "1",
                "--out",
                str(trained / "never"),
            ]
        )
        == 2
    )
    assert "trained for task 'left'" in capsys.readouterr().err
    assert not (trained / "never").exists()


def _idc_checkpoint():
    from idc_planning.resources import config_dir

    return config_dir() / "models" / "left.pt"
