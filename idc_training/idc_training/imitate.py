"""Imitation of the MPC baseline as a start for GEP (``python -m idc_training imitate``).

The MPC solves the paper's OCP (eq. 1) for every candidate with Ipopt and follows the cheapest: slow (about
a quarter of a second per decision here) but it passes the unprotected left turn that GEP on 2 cores has not
learned. Its decisions are labels for both networks:

* the actor regresses the MPC's first action (normalized) from the observation of the path it chose;
* the critic regresses the MPC's optimal cost of every candidate from that candidate's observation (the
  quantity the critic stands for: the optimal cost-to-go along a path).

States come from closed-loop SUMO episodes of the training environment; with ``--policy`` and
``--mpc-share`` < 1 the given checkpoint drives part of the time while the MPC still labels every state
(DAgger: the labels then cover the states the learned policy visits). The result is an ordinary checkpoint
with the train/serve contract: the tracker runs it, and ``train --init-from`` continues it with GEP.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from idc_planning.settings import setting


@dataclass(frozen=True)
class ImitationSettings:
    states: int = setting(4000, ge=10, doc="labelled states to collect")
    mpc_share: float = setting(
        1.0, ge=0.0, le=1.0, doc="probability that the MPC's action drives a step (else --policy drives: DAgger)"
    )
    epochs: int = setting(200, ge=1, doc="passes over the data")
    batch_size: int = setting(256, ge=8, doc="states per gradient step")
    lr: float = setting(1e-3, gt=0.0, doc="Adam learning rate (decays linearly to 5 % of it)")
    hidden: tuple[int, ...] = setting((256, 256), doc="hidden layer sizes (as the GEP presets)")
    max_cost: float = setting(1000.0, gt=0.0, doc="critic targets are clipped here (failed solves rank last)")
    start_in_junction_fraction: float = setting(
        0.25, ge=0.0, le=1.0, doc="episodes starting inside the junction (as in training)"
    )


@dataclass(frozen=True)
class CollectJob:
    scenario: str
    task: str
    states: int
    seed: int
    policy: str | None
    mpc_share: float
    start_in_junction_fraction: float


_COUNTER = None  # states labelled so far, shared with the parent (progress bar)


def _init_worker(counter) -> None:
    global _COUNTER
    _COUNTER = counter


def _collect(job: CollectJob) -> dict:
    """One worker: its own SUMO, the MPC labelling every state (spawned process: libsumo is a singleton)."""
    from idc_control.checkpoint import load_policy
    from idc_control.mpc import MPCController
    from idc_control.situation import TaskContext, build_situation
    from idc_control.encoder import encode
    from idc_planning.planner import pregenerated_paths
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    from .config import EnvSettings
    from .env import SamplingEnv

    scenario = load_scenario(resolve_config(job.scenario))
    ctx = TaskContext(scenario, job.task)
    paths = pregenerated_paths(scenario, job.task)
    env = SamplingEnv(
        ctx,
        paths,
        EnvSettings(warm_up_s=60.0, start_in_junction_fraction=job.start_in_junction_fraction),
        seed=job.seed,
    )
    mpc = MPCController(ctx, paths)
    actor = load_policy(job.policy, ctx).actor_np if job.policy else None
    rng = np.random.default_rng(job.seed)
    obs, costs, chosen, action, outcomes = [], [], [], [], []
    try:
        while len(obs) < job.states:
            if env.ego is None:
                env.reset()
                mpc.reset()
            veh = env.sim.vehicles()
            lights = env.sim.light_states()
            d = mpc.decide(env.ego, veh, lights)
            o = np.stack(
                [
                    encode(ctx, build_situation(ctx, env.ego, veh, lights, env.arrays, path_index=k), env.arrays)
                    for k in range(len(paths))
                ]
            )
            label = np.clip(env.scaling.to_normalized(d.u0), -1.0, 1.0)
            obs.append(o.astype(np.float32))
            costs.append(d.costs)
            chosen.append(d.chosen)
            action.append(label)
            if _COUNTER is not None:
                with _COUNTER.get_lock():
                    _COUNTER.value += 1
            drive = label if actor is None or rng.random() < job.mpc_share else actor(o[d.chosen])
            outcome = env.step(np.asarray(drive, float))
            if outcome is not None:
                outcomes.append(outcome)
                env.end_episode()
    finally:
        env.close()
    return {
        "obs": np.stack(obs),
        "costs": np.stack(costs),
        "chosen": np.array(chosen),
        "action": np.stack(action).astype(np.float32),
        "outcomes": outcomes,
    }


def collect(
    scenario: str,
    task: str,
    states: int,
    seed: int = 0,
    workers: int = 1,
    policy: str | None = None,
    mpc_share: float = 1.0,
    start_in_junction_fraction: float = 0.25,
    progress: bool = True,
) -> dict:
    """MPC-labelled states: ``obs`` (N, K, D), ``costs`` (N, K), ``chosen`` (N,), ``action`` (N, 2)."""
    from tqdm import tqdm

    per = [states // workers + (w < states % workers) for w in range(workers)]
    jobs = [
        CollectJob(scenario, task, n, seed * 1000 + w, policy, mpc_share, start_in_junction_fraction)
        for w, n in enumerate(per)
        if n
    ]
    t0 = time.perf_counter()
    ctx = mp.get_context("spawn")
    counter = ctx.Value("i", 0)
    with (
        ctx.Pool(len(jobs), initializer=_init_worker, initargs=(counter,)) as pool,
        tqdm(total=states, desc=f"MPC labels ({len(jobs)} workers)", unit="state", disable=not progress) as bar,
    ):
        pending = pool.map_async(_collect, jobs)
        while not pending.ready():
            pending.wait(1.0)
            bar.update(counter.value - bar.n)
        parts = pending.get()
        bar.update(counter.value - bar.n)
    data = {k: np.concatenate([p[k] for p in parts]) for k in ("obs", "costs", "chosen", "action")}
    data["outcomes"] = [o for p in parts for o in p["outcomes"]]
    data["seconds"] = time.perf_counter() - t0
    return data


def fit(obs_dim: int, data: dict, settings: ImitationSettings, seed: int = 0, progress: bool = True):
    """Actor and critic regressed on the MPC's labels; returns (actor, critic, final losses)."""
    import torch
    from tqdm import tqdm

    from idc_control.networks import Actor, Critic

    torch.manual_seed(seed)
    obs = torch.as_tensor(data["obs"], dtype=torch.float32)  # (N, K, D)
    n, k, _ = obs.shape
    chosen = torch.as_tensor(data["chosen"], dtype=torch.long)
    x_actor = obs[torch.arange(n), chosen]
    y_actor = torch.as_tensor(data["action"], dtype=torch.float32)
    cost = np.asarray(data["costs"], float)
    cost = np.where(np.isfinite(cost), np.minimum(cost, settings.max_cost), settings.max_cost)
    x_critic = obs.reshape(n * k, -1)
    y_critic = torch.as_tensor(cost.reshape(-1), dtype=torch.float32)
    actor, critic = Actor(obs_dim, settings.hidden), Critic(obs_dim, settings.hidden)
    with torch.no_grad():  # start the critic at the mean cost: Adam moves a bias only ~lr per step
        mean = float(y_critic.mean())
        critic.net[-1].bias.fill_(mean + math.log(-math.expm1(-mean)) if mean > 1e-6 else 0.0)
    # one Adam each: its steps do not depend on the loss scale (actions in [-1, 1], costs up to max_cost)
    opts = [torch.optim.Adam(net.parameters(), lr=settings.lr) for net in (actor, critic)]
    steps = settings.epochs * max(1, math.ceil(n / settings.batch_size))
    scheds = [torch.optim.lr_scheduler.LambdaLR(o, lambda i: 1.0 - 0.95 * min(i / steps, 1.0)) for o in opts]
    gen = torch.Generator().manual_seed(seed)
    losses = {}
    for _ in tqdm(range(settings.epochs), desc="fit actor + critic", disable=not progress):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, settings.batch_size):
            b = perm[i : i + settings.batch_size]
            la = ((actor(x_actor[b]) - y_actor[b]) ** 2).mean()
            rows = (b[:, None] * k + torch.arange(k)).reshape(-1)
            lc = ((critic(x_critic[rows]) - y_critic[rows]) ** 2).mean()
            for o in opts:
                o.zero_grad()
            (la + lc).backward()  # disjoint parameters: each network gets its own loss's gradient
            for o, sc in zip(opts, scheds):
                o.step()
                sc.step()
            losses = {"actor_mse": la.item(), "critic_mse": lc.item()}
    with torch.no_grad():
        pick = critic(x_critic).reshape(n, k).argmin(-1)
        losses["critic_picks_mpc_path"] = float((pick == chosen).float().mean())
    return actor, critic, losses


def imitate(
    scenario_file: str,
    task: str,
    out: Path,
    settings: ImitationSettings = ImitationSettings(),
    seed: int = 0,
    workers: int = 1,
    policy: str | None = None,
    data_files: tuple[str, ...] = (),
    progress: bool = True,
) -> dict:
    """Collect MPC labels (plus any earlier ``data_files``), fit both networks, save ``out/model.pt``."""
    from idc_control.checkpoint import contract, save_checkpoint
    from idc_control.situation import TaskContext
    from idc_control.vehicle import ActionScaling
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario
    from idc_planning.settings import to_mapping

    scenario = load_scenario(resolve_config(scenario_file))
    ctx = TaskContext(scenario, task)
    out.mkdir(parents=True, exist_ok=True)
    new = collect(
        scenario_file,
        task,
        settings.states,
        seed,
        workers,
        policy,
        settings.mpc_share,
        settings.start_in_junction_fraction,
        progress,
    )
    np.savez_compressed(out / "data.npz", **{k: new[k] for k in ("obs", "costs", "chosen", "action")})
    data = {k: new[k] for k in ("obs", "costs", "chosen", "action")}
    for f in data_files:
        old = np.load(f)
        if old["obs"].shape[1:] != data["obs"].shape[1:]:
            raise ValueError(f"{f}: observations of shape {old['obs'].shape[1:]}, expected {data['obs'].shape[1:]}")
        data = {k: np.concatenate([data[k], old[k]]) for k in data}
    t0 = time.perf_counter()
    actor, critic, losses = fit(ctx.layout.dim, data, settings, seed, progress)
    meta = contract(ctx, settings.hidden, ActionScaling.from_vehicle(ctx.vehicle))
    outcomes = {o: new["outcomes"].count(o) for o in sorted(set(new["outcomes"]))}
    meta.update(
        {
            "training": {"imitation": to_mapping(settings), "encoder": to_mapping(ctx.settings)},
            "iteration": 0,
            "wall_time_s": new["seconds"] + time.perf_counter() - t0,
        }
    )
    save_checkpoint(out / "model.pt", actor, critic, meta)
    summary = {
        "task": task,
        "states": int(len(data["obs"])),
        "new_states": int(len(new["obs"])),
        "collect_seconds": new["seconds"],
        "fit": losses,
        "mpc_episode_outcomes": outcomes,
        "policy": policy,
        "mpc_share": settings.mpc_share,
        "data_files": list(data_files),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
