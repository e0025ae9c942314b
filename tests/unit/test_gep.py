"""GEP learner: penalty falls on a fixed batch; checkpoints round-trip; a mismatched checkpoint is refused."""

import math

import numpy as np
import pytest
import torch

from idc_control.checkpoint import CheckpointError, contract, load_policy, save_checkpoint
from idc_control.situation import Situation, TaskContext
from idc_control.encoder import encode
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario
from idc_training.config import PRESETS, make_config
from idc_training.gep import GEPLearner, frozen_columns, resolve_actor_precision


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(resolve_config("crossroad"))


def _leader_batch(ctx, learner, n=64):
    """Ego at 7 m/s on the lead-in, a stopped car 12 m ahead on its lane: it must brake."""
    arr = learner.arrays
    seg = np.full(n, 150)
    k = np.arange(n) % arr.xy.shape[0]
    ego = np.zeros((n, 6), np.float32)
    ego[:, :2] = arr.xy.numpy()[k, seg]
    ego[:, 2] = 7.0
    ego[:, 4] = math.pi / 2
    others = np.tile(ctx.slots.placeholder_xy[None], (n, 1, 1))
    others = np.concatenate([others, np.zeros((n, ctx.layout.n_slots, 2))], -1).astype(np.float32)
    others[:, :, 3] = ctx.slots.placeholder_phi
    others[:, 0, :2] = ego[:, :2] + np.array([0.0, 12.0])
    others[:, 0, 3] = math.pi / 2
    return Situation(ego, others, np.tile(ctx.slots.curvature, (n, 1)).astype(np.float32), k, seg)


@pytest.mark.parametrize("precision, frame", [("float32", "map"), ("bfloat16", "map"), ("float32", "ego")])
def test_short_gep_run_lowers_penalty_on_a_fixed_batch(scenario, precision, frame):
    torch.set_num_threads(1)
    cfg = make_config(
        "quick",
        {
            "batch_size": 64,
            "horizon": 20,
            "compile": False,
            "rho_init": 10.0,
            "actor_precision": precision,
            "encoder": {"frame": frame},
        },
    )
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
    batch = _leader_batch(ctx, learner)
    first = learner.update(batch)
    for _ in range(60):
        last = learner.update(batch)
    assert first["J_penalty"] > 1.0  # the untrained actor runs into the stopped car
    assert last["J_penalty"] < 0.3 * first["J_penalty"]
    assert learner.iteration == 61 and np.isfinite(last["J_critic"])


def test_rollout_in_chunks_equals_the_rollout_in_one_piece(scenario):
    """compile_steps cuts the horizon into graphs; 12 steps as 5 + 5 + 2 must give what 12 in one call give: the
    first step's observation, the summed cost and penalty to rounding (a chunk boundary that dropped or repeated a step,
    or restarted the state, would change them)."""
    torch.set_num_threads(1)
    out = {}
    for steps in (5, 12):
        cfg = make_config("quick", {"batch_size": 16, "horizon": 12, "compile": False, "compile_steps": steps})
        ctx = TaskContext(scenario, "left", cfg.encoder)
        learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
        with torch.no_grad():
            out[steps] = learner.rollout(learner.to_torch(_leader_batch(ctx, learner, 16)))
    for a, b in zip(out[5], out[12]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)  # float32 sums in another order
    assert float(out[12][2].mean()) > 1.0  # the stopped leader is run into: the penalty term is really summed


def test_bfloat16_actor_rolls_out_close_to_float32(scenario):
    """actor_precision bfloat16 runs the actor's products in bfloat16 (8 mantissa bits): the same weights give a
    rollout that differs (autocast is on) by well under the cost's own scale."""
    torch.set_num_threads(1)
    out = {}
    for precision in ("float32", "bfloat16"):
        cfg = make_config("quick", {"batch_size": 32, "horizon": 20, "compile": False, "actor_precision": precision})
        ctx = TaskContext(scenario, "left", cfg.encoder)
        learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
        with torch.no_grad():
            out[precision] = learner.rollout(learner.to_torch(_leader_batch(ctx, learner, 32)))
    (obs_a, cost_a, pen_a), (obs_b, cost_b, pen_b) = out["float32"], out["bfloat16"]
    torch.testing.assert_close(obs_a, obs_b)  # the first observation comes before any action
    assert not torch.equal(cost_a, cost_b)
    torch.testing.assert_close(cost_b, cost_a, rtol=0.02, atol=0.0)
    torch.testing.assert_close(pen_b, pen_a, rtol=0.05, atol=1e-3)


def test_braking_leaders_in_the_rollout_penalise_closing_up_on_a_moving_leader(scenario):
    """A leader 9 m ahead at the ego's 7 m/s: harmless at F_pred's constant speed, a conflict if it may brake
    (own_route_decel_mps2)."""
    torch.set_num_threads(1)
    pens = {}
    for decel in (0.0, 3.0):
        cfg = make_config("quick", {"batch_size": 16, "horizon": 30, "compile": False, "own_route_decel_mps2": decel})
        ctx = TaskContext(scenario, "left", cfg.encoder)
        learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
        batch = _leader_batch(ctx, learner, 16)
        batch.others[:, 0, 1] -= 3.0  # 9 m ahead
        batch.others[:, 0, 2] = 7.0  # moving as fast as the ego
        torch.nn.init.zeros_(learner.actor.net[-1].weight)  # hold speed and steering: no braking by the actor
        torch.nn.init.zeros_(learner.actor.net[-1].bias)
        with torch.no_grad():
            _, _, j_pen = learner.rollout(learner.to_torch(batch))
        pens[decel] = float(j_pen.mean())
    assert pens[0.0] < 1e-3  # the constant-speed leader keeps its distance
    assert pens[3.0] > 1.0  # the braking one is run into


def test_frozen_inputs_keep_their_weights_while_the_others_learn(scenario):
    torch.set_num_threads(1)
    cfg = make_config("quick", {"batch_size": 16, "horizon": 5, "compile": False, "frozen_inputs": ["dl0", "red"]})
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
    cols = frozen_columns(ctx.layout.names, cfg.frozen_inputs)
    names = [ctx.layout.names[i] for i in cols]
    assert names == [n for n in ctx.layout.names if n.startswith(("dl0.", "red0.", "red1."))] and len(names) == 12
    before = {
        m: net.net[0].weight.detach().clone() for m, net in (("actor", learner.actor), ("critic", learner.critic))
    }
    batch = _leader_batch(ctx, learner, 16)  # the stopped leader sits in slot dl0: its inputs get gradients
    for _ in range(3):
        learner.update(batch)
    for m, net in (("actor", learner.actor), ("critic", learner.critic)):
        w = net.net[0].weight.detach()
        torch.testing.assert_close(w[:, cols], before[m][:, cols], rtol=0, atol=0)
        free = [i for i in range(len(ctx.layout.names)) if i not in cols]
        assert (w[:, free] - before[m][:, free]).abs().max() > 1e-6, m


def test_frozen_inputs_that_name_nothing_are_refused_by_name(scenario):
    names = TaskContext(scenario, "left").layout.names
    assert frozen_columns(names, ["lu0.x"]) == [names.index("lu0.x")]
    assert frozen_columns(names, []) == []
    with pytest.raises(ValueError, match="'xu'.*slots: ego, dl0"):
        frozen_columns(names, ["xu"])


def test_the_paper_preset_is_table_iii_with_the_papers_models_and_observation():
    """``quick`` has its own learning rates, models and observation; ``paper`` must stay Table III."""
    cfg = PRESETS["paper"]
    assert (cfg.iterations, cfg.batch_size, cfg.horizon, cfg.buffer_size, cfg.hidden) == (
        200000,
        1024,
        25,
        500000,
        (256, 256),
    )
    assert (cfg.rho_init, cfg.rho_amplifier, cfg.rho_interval) == (1.0, 1.1, 10000)
    assert cfg.actor_lr == (3e-4, 1e-5) and cfg.critic_lr == (8e-4, 1e-5)
    assert cfg.own_route_decel_mps2 == 0.0 and cfg.priority_accel_mps2 == 0.0 and cfg.lateral_accel_weight == 0.0
    assert cfg.encoder.frame == "map" and not cfg.encoder.own_route_leaders_only
    assert cfg.actor_precision == "float32"
    quick = PRESETS["quick"]
    assert quick.encoder.frame == "ego" and quick.actor_precision == "auto" and quick.own_route_decel_mps2 == 2.5


@pytest.mark.parametrize(
    "avx512_bf16, amx, want", [(True, False, "bfloat16"), (False, True, "bfloat16"), (False, False, "float32")]
)
def test_auto_precision_is_bfloat16_only_on_a_cpu_that_computes_it(scenario, monkeypatch, avx512_bf16, amx, want):
    """Without AVX512_BF16 or AMX the CPU emulates bfloat16, slower than float32: ``auto`` must not pick it there.
    The learner records what it resolved (the run's summary and checkpoint carry it)."""
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    cpu = torch.device("cpu")
    assert resolve_actor_precision("auto", cpu) == want
    assert [resolve_actor_precision(p, cpu) for p in ("float32", "bfloat16")] == ["float32", "bfloat16"]
    cfg = make_config("quick", {"batch_size": 8, "horizon": 2, "compile": False})
    learner = GEPLearner(TaskContext(scenario, "left", cfg.encoder), pregenerated_paths(scenario, "left"), cfg)
    assert learner.actor_precision == want


def test_a_nested_override_keeps_the_presets_other_keys():
    cfg = make_config("quick", {"env": {"start_in_junction_lights": ["green", "yellow", "red"]}})
    assert cfg.env.start_in_junction_lights == ("green", "yellow", "red")
    assert cfg.env.start_in_junction_fraction == 0.25  # the quick preset's, not EnvSettings' default 0
    with pytest.raises(ValueError, match="env.start_in_junction_lights"):
        make_config("quick", {"env": {"start_in_junction_lights": ["blue"]}})


def test_rho_is_amplified_every_m_iterations(scenario):
    cfg = make_config(
        "quick",
        {
            "batch_size": 8,
            "horizon": 2,
            "compile": False,
            "rho_init": 2.0,
            "rho_amplifier": 1.5,
            "rho_interval": 3,
            "rho_max": 4.0,
        },
    )
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg)
    batch = _leader_batch(ctx, learner, 8)
    rhos = [learner.update(batch)["rho"] for _ in range(8)]
    assert rhos == [2.0, 2.0, 2.0, 3.0, 3.0, 3.0, 4.0, 4.0]  # amplified at 3 and 6, capped at rho_max


def test_a_continued_run_takes_the_schedules_learning_rates_at_its_iteration(scenario, recwarn):
    cfg = make_config(
        "quick",
        {
            "batch_size": 8,
            "horizon": 2,
            "compile": False,
            "iterations": 100,
            "actor_lr": [1e-3, 1e-4],
            "critic_lr": [2e-3, 2e-4],
        },
    )
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg)
    learner.continue_at(40)
    assert learner.iteration == 40 and learner.sched_actor.last_epoch == 40
    assert learner.opt_actor.param_groups[0]["lr"] == pytest.approx(1e-3 + 0.4 * (1e-4 - 1e-3))
    assert learner.opt_critic.param_groups[0]["lr"] == pytest.approx(2e-3 + 0.4 * (2e-4 - 2e-3))
    assert not [w for w in recwarn if "lr_scheduler" in str(w.message)]
    learner.update(_leader_batch(ctx, learner, 8))
    assert learner.iteration == 41
    assert learner.opt_actor.param_groups[0]["lr"] == pytest.approx(1e-3 + 0.41 * (1e-4 - 1e-3))


def _policy_meta(ctx, cfg, learner) -> dict:
    """A checkpoint's meta as training writes it: the contract and the training config (the tracker builds its
    encoder from the latter)."""
    from idc_planning.settings import to_mapping

    return {**contract(ctx, cfg.hidden, learner.model.scaling), "training": to_mapping(cfg)}


def test_checkpoint_round_trip_and_refusal(scenario, tmp_path):
    cfg = make_config("quick", {"compile": False})
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg)
    path = tmp_path / "model.pt"
    save_checkpoint(path, learner.actor, learner.critic, _policy_meta(ctx, cfg, learner))
    policy = load_policy(path, ctx)
    batch = _leader_batch(ctx, learner, 4)
    obs = encode(ctx, learner.to_torch(batch), learner.arrays)
    with torch.no_grad():
        torch.testing.assert_close(policy.actor(obs), learner.actor(obs))
        np.testing.assert_allclose(
            policy.actor_np(obs.numpy().astype(np.float64)), learner.actor(obs).numpy(), atol=1e-5
        )
        np.testing.assert_allclose(
            policy.critic_np(obs.numpy().astype(np.float64)), learner.critic(obs).numpy(), rtol=1e-4, atol=1e-5
        )
    with pytest.raises(CheckpointError, match="trained for task 'left'.*runs task 'right'"):
        load_policy(path, TaskContext(scenario, "right", cfg.encoder))
    other = load_scenario(resolve_config("testroad"))
    with pytest.raises(CheckpointError, match="scenario 'crossroad'.*'testroad'"):
        load_policy(path, TaskContext(other, "left", cfg.encoder))
    from dataclasses import replace

    with pytest.raises(CheckpointError, match="observation layout differs"):
        load_policy(path, TaskContext(scenario, "left", replace(cfg.encoder, preview_m=(5.0,))))
    # a policy trained with the left turn's yield wall is refused where the wall is off, and the other way round;
    # a training run may still start from its weights (train --init-from)
    no_walls = TaskContext(scenario, "left", replace(cfg.encoder, yield_wall=False))
    with pytest.raises(CheckpointError, match=r"yield walls for \['ud'\].*for no route"):
        load_policy(path, no_walls)
    assert load_policy(path, no_walls, same_geometry=False).meta["observation"]["yield_walls"] == ["ud"]
    # a checkpoint from before yield walls runs without them (what it was trained with)
    from idc_control.tracker import load_tracker

    meta = _policy_meta(ctx, cfg, learner)
    meta["observation"].pop("yield_walls")
    old = tmp_path / "before_walls.pt"
    save_checkpoint(old, learner.actor, learner.critic, meta)
    assert load_tracker(old, scenario, "left").ctx.yield_walls == []
    assert load_tracker(path, scenario, "left").ctx.yield_walls == ["ud"]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_policy(junk, ctx)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_policy(tmp_path / "missing.pt", ctx)


def test_tracker_shield_keeps_clear_of_the_yield_wall(scenario, tmp_path):
    """A left-turn tracker trained with walls, waiting before the oncoming lane with a car coming: the wall is
    one of the vehicles its shield checks; with the oncoming car gone, it is not."""
    from idc_control.situation import vehicle_fields
    from idc_control.situation import VehicleArrays
    from idc_control.right_of_way import yield_zones
    from idc_control.tracker import load_tracker

    cfg = make_config("quick", {"compile": False})
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg)
    path = tmp_path / "walls.pt"
    save_checkpoint(path, learner.actor, learner.critic, _policy_meta(ctx, cfg, learner))
    tracker = load_tracker(path, scenario, "left")
    tracker.set_candidates(pregenerated_paths(scenario, "left"))
    (z,) = yield_zones(tracker.ctx, tracker.arrays)
    n = int(tracker.arrays.n_points[0])
    i = int(np.searchsorted(tracker.arrays.s[0, :n], z.s_in - 8.0))
    ego = np.array([*tracker.arrays.xy[0, i], 0.0, 0.0, tracker.arrays.heading[0, i], 0.0])
    oncoming = VehicleArrays(
        np.array([-5.625]),
        np.array([10.0]),
        np.array([-math.pi / 2]),
        np.array([8.0]),
        np.array([scenario.routes["ud"].index]),
    )
    lights = {"ns": "green"}
    tracker.step(ego, oncoming, lights)
    others, _, _ = tracker._shield_vehicles(ego, vehicle_fields(oncoming), lights)
    assert np.all(np.isclose(others, z.wall), axis=-1).any()
    tracker.step(ego, VehicleArrays.empty(), lights)
    others, _, _ = tracker._shield_vehicles(ego, vehicle_fields(VehicleArrays.empty()), lights)
    assert not np.all(np.isclose(others, z.wall), axis=-1).any()


def test_a_checkpoint_widens_to_a_layout_with_more_routes(scenario, tmp_path):
    """train --init-from onto a task that watches one more route: the old entries keep their weights, the new
    ones start at zero (the networks compute what they did), and a layout that lost entries is refused."""
    import yaml

    from idc_control.checkpoint import load_policy_widened

    data = yaml.safe_load(resolve_config("crossroad").read_text())
    groups = data["tasks"]["left"]["interested"]
    fewer = [g for g in groups if g["route"] != "lu"]
    assert len(fewer) < len(groups), "the crossroad's left turn watches the E-W left-turners (lu)"
    data["tasks"]["left"]["interested"] = fewer
    narrow_yaml = tmp_path / "narrow.yaml"
    narrow_yaml.write_text(yaml.safe_dump(data))
    narrow = TaskContext(load_scenario(narrow_yaml), "left")
    wide = TaskContext(scenario, "left")
    cfg = make_config("quick", {"batch_size": 16, "compile": False})
    learner = GEPLearner(narrow, pregenerated_paths(narrow.scenario, "left"), cfg, "cpu", 0)
    for p in learner.actor.parameters():  # non-trivial weights everywhere
        torch.nn.init.normal_(p, std=0.1)
    path = tmp_path / "narrow.pt"
    save_checkpoint(path, learner.actor, learner.critic, contract(narrow, cfg.hidden, learner.model.scaling))

    policy, added = load_policy_widened(path, wide)
    assert added == [f"lu{i}.{f}" for i in range(2) for f in ("x", "y", "v", "phi")]
    rng = np.random.default_rng(0)
    obs_wide = rng.normal(size=(32, wide.layout.dim))
    cols = [wide.layout.index(n) for n in narrow.layout.names]
    with torch.no_grad():
        before = learner.actor(torch.as_tensor(obs_wide[:, cols], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(policy.actor_np(obs_wide), before, atol=1e-5)
    obs_wide[:, [wide.layout.index(n) for n in added]] += 5.0  # the new inputs do not matter yet
    np.testing.assert_allclose(policy.actor_np(obs_wide), before, atol=1e-5)
    assert policy.meta["observation"]["names"] == list(wide.layout.names)

    save_checkpoint(tmp_path / "wide.pt", policy.actor, policy.critic, policy.meta)
    with pytest.raises(CheckpointError, match=r"lacks \['lu0.x'"):
        load_policy_widened(tmp_path / "wide.pt", narrow)
    with pytest.raises(CheckpointError, match="observation layout differs"):
        load_policy(path, wide)  # the tracker still insists on the exact layout


def _left_without_rd(tmp_path, name: str, **task_changes):
    """A crossroad whose left turn does not watch the E-W left-turners rd (as in checkpoints older than the rd
    slots), with ``task_changes`` to the left task's definition, and a checkpoint of random weights trained for it."""
    import yaml

    data = yaml.safe_load(resolve_config("crossroad").read_text())
    left = data["tasks"]["left"]
    left["interested"] = [g for g in left["interested"] if g["route"] != "rd"]
    assert len(left["interested"]) == 5, "the crossroad's left turn watches rd"
    left.update(task_changes)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    ctx = TaskContext(load_scenario(path), "left")
    cfg = make_config("quick", {"batch_size": 16, "compile": False})
    learner = GEPLearner(ctx, pregenerated_paths(ctx.scenario, "left"), cfg, "cpu", 0)
    for p in list(learner.actor.parameters()) + list(learner.critic.parameters()):
        torch.nn.init.normal_(p, std=0.1)
    ckpt = tmp_path / f"{name}.pt"
    save_checkpoint(ckpt, learner.actor, learner.critic, contract(ctx, cfg.hidden, learner.model.scaling))
    return ctx, learner, ckpt


def test_widen_fits_a_checkpoint_to_a_task_that_watches_more_routes_for_the_tracker(scenario, tmp_path, capsys):
    """``python -m idc_training widen``: a model trained before the left turn watched rd loads in the tracker
    (exact layout and hash) and decides as before; one whose task geometry changed otherwise is refused."""
    from idc_training.cli import main

    narrow, learner, ckpt = _left_without_rd(tmp_path, "narrow")
    wide = TaskContext(scenario, "left")
    with pytest.raises(CheckpointError, match="observation layout differs"):
        load_policy(ckpt, wide)
    assert main(["widen", str(ckpt), "--out", str(tmp_path / "wide.pt")]) == 0
    assert "rd0.x, rd0.y" in capsys.readouterr().out
    policy = load_policy(tmp_path / "wide.pt", wide)  # what the tracker does: exact contract
    assert policy.meta["widened_from"] == list(narrow.layout.names)
    obs = np.random.default_rng(3).normal(size=(64, wide.layout.dim))
    cols = [wide.layout.index(n) for n in narrow.layout.names]
    with torch.no_grad():
        x = torch.as_tensor(obs[:, cols], dtype=torch.float32)
        actor_before, critic_before = learner.actor(x).numpy(), learner.critic(x).numpy()
    np.testing.assert_allclose(policy.actor_np(obs), actor_before, atol=1e-5)
    np.testing.assert_allclose(policy.critic_np(obs), critic_before, rtol=1e-5, atol=1e-5)
    assert main(["widen", str(tmp_path / "wide.pt")]) == 0  # a second time: nothing to do, file unchanged
    assert "nothing to do" in capsys.readouterr().out

    _, _, moved = _left_without_rd(tmp_path, "moved", control_distance_m=12.0)
    assert main(["widen", str(moved), "--out", str(tmp_path / "moved_wide.pt")]) == 2
    assert "the geometry changed, not only the watched routes" in capsys.readouterr().err
    assert not (tmp_path / "moved_wide.pt").exists()


def test_an_ego_frame_policy_runs_in_the_tracker_with_its_own_encoder(scenario, tmp_path):
    """A checkpoint trained with ``encoder.frame: ego`` carries the setting (its training config); the tracker
    builds that encoder from it, so its observation is the training encoder's, and its actor command is the
    training actor's on that observation."""
    from idc_control.situation import VehicleArrays, build_situation
    from idc_control.encoder import encode
    from idc_control.tracker import load_tracker
    from idc_planning.settings import to_mapping

    cfg = make_config("quick", {"compile": False, "hidden": (16, 16), "encoder": {"frame": "ego"}})
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=3)
    meta = {**contract(ctx, cfg.hidden, learner.model.scaling), "training": to_mapping(cfg)}
    path = tmp_path / "ego_frame.pt"
    save_checkpoint(path, learner.actor, learner.critic, meta)
    tracker = load_tracker(path, scenario, "left")
    assert tracker.ctx.settings.frame == "ego" and tracker.ctx.layout.names == ctx.layout.names
    tracker.set_candidates(pregenerated_paths(scenario, "left"))
    ego = np.array([1.875, -45.0, 5.0, 0.0, math.pi / 2, 0.0])
    leader = VehicleArrays(
        np.array([1.875]),
        np.array([-33.0]),
        np.array([math.pi / 2]),
        np.array([3.0]),
        np.array([scenario.routes["dl"].index]),
    )
    decision = tracker.step(ego, leader, {"ns": "green"})
    assert np.isfinite(decision.command).all() and decision.stop_reason is None
    k = tracker.chosen
    sit = build_situation(ctx, ego, leader, {"ns": "green"}, tracker.arrays, k)
    obs = encode(ctx, sit, tracker.arrays)
    with torch.no_grad():
        want = learner.model.scaling.to_physical(learner.actor(torch.as_tensor(obs[None], dtype=torch.float32)))
    np.testing.assert_allclose(decision.raw_action, want.numpy()[0], rtol=1e-4, atol=1e-5)


def test_priority_traffic_speeds_up_in_the_rollout_when_configured(scenario):
    """priority_accel_mps2: the left turn's oncoming (yield_to) slots that move speed up to the traffic's top
    speed; standing ones (placeholders, a car at red) and other routes keep F_pred's constant speed."""
    torch.set_num_threads(1)
    ctx = TaskContext(scenario, "left", make_config("quick").encoder)
    ud = [j for j, r in enumerate(ctx.slots.route) if r in ctx.spec.yield_to]
    dl = ctx.slots.route.index("dl")
    assert list(ctx.spec.yield_to) == ["ud"] and len(ud) >= 2
    speeds = {}
    for accel in (0.0, 2.6):
        cfg = make_config(
            "quick", {"batch_size": 8, "compile": False, "priority_accel_mps2": accel, "own_route_decel_mps2": 0.0}
        )  # the leader at F_pred's constant speed
        learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
        sit = learner.to_torch(_leader_batch(ctx, learner, 4))
        sit.others[:, ud[0], 2] = 1.0  # an oncoming car starting up
        sit.others[:, ud[1], 2] = 7.5  # one near the top speed (8 m/s)
        sit.others[:, dl, 2] = 1.0  # the ego's leader
        for _ in range(10):  # 1 s
            sit = learner.model.step(sit, torch.zeros(4, 2))
        speeds[accel] = sit.others[0, :, 2]
    torch.testing.assert_close(speeds[0.0][[ud[0], ud[1], dl]], torch.tensor([1.0, 7.5, 1.0]))
    torch.testing.assert_close(speeds[2.6][[ud[0], ud[1], dl]], torch.tensor([3.6, 8.0, 1.0]))
    standing = [j for j in range(ctx.layout.n_slots) if j not in (ud[0], ud[1], dl)]
    assert torch.all(speeds[2.6][standing] == 0.0)  # placeholders stay where they are


def test_a_learning_rate_of_zero_freezes_that_network(scenario):
    """critic_lr [0, 0]: the actor learns, the critic stays exactly as it was (continuing an actor against a
    fixed critic); the schedule does not divide by the zero start."""
    torch.set_num_threads(1)
    cfg = make_config("quick", {"batch_size": 16, "horizon": 5, "compile": False, "critic_lr": [0.0, 0.0]})
    ctx = TaskContext(scenario, "left", cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, "left"), cfg, seed=0)
    learner.continue_at(500)
    critic0 = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    actor0 = {k: v.clone() for k, v in learner.actor.state_dict().items()}
    batch = _leader_batch(ctx, learner, 16)
    for _ in range(3):
        m = learner.update(batch)
    assert np.isfinite(m["J_critic"]) and learner.opt_critic.param_groups[0]["lr"] == 0.0
    for k, v in learner.critic.state_dict().items():
        assert torch.equal(v, critic0[k])
    assert any(not torch.equal(v, actor0[k]) for k, v in learner.actor.state_dict().items())


def test_resumed_state_takes_the_configs_learning_rates(scenario):
    """A run resumed with new ``critic_lr`` / ``actor_lr`` uses them (the saved schedule's base rate used to
    win: a resume with ``critic_lr: [0, 0]`` kept the saved 1e-12); the same config resumes at
    exactly the saved rates."""
    torch.set_num_threads(1)
    base = {"batch_size": 16, "horizon": 5, "compile": False, "iterations": 1000}
    cfg = make_config("quick", base)
    ctx = TaskContext(scenario, "left", cfg.encoder)
    paths = pregenerated_paths(scenario, "left")
    learner = GEPLearner(ctx, paths, cfg, seed=0)
    learner.continue_at(400)
    learner.update(_leader_batch(ctx, learner, 16))
    state = learner.state_dict()
    rates = [learner.opt_actor.param_groups[0]["lr"], learner.opt_critic.param_groups[0]["lr"]]

    same = GEPLearner(ctx, paths, cfg, seed=1)
    same.load_state_dict(state)
    assert [same.opt_actor.param_groups[0]["lr"], same.opt_critic.param_groups[0]["lr"]] == pytest.approx(rates)

    new = make_config("quick", {**base, "critic_lr": [0.0, 0.0], "actor_lr": [2e-4, 2e-5]})
    changed = GEPLearner(ctx, paths, new, seed=1)
    changed.load_state_dict(state)
    assert changed.opt_critic.param_groups[0]["lr"] == 0.0
    assert changed.opt_actor.param_groups[0]["lr"] == pytest.approx(2e-4 + (2e-5 - 2e-4) * 401 / 1000)
    changed.update(_leader_batch(ctx, changed, 16))  # the schedule goes on from there
    assert changed.opt_actor.param_groups[0]["lr"] == pytest.approx(2e-4 + (2e-5 - 2e-4) * 402 / 1000)
    assert changed.opt_critic.param_groups[0]["lr"] == 0.0
