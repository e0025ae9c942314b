"""Training speed: seconds per GEP iteration (batch x horizon) and sampling-environment steps per second."""

from __future__ import annotations

import time

import numpy as np

from idc_control.situation import Situation, TaskContext
from idc_planning.planner import pregenerated_paths
from idc_planning.scenario import Scenario

from .config import make_config
from .gep import GEPLearner


def synthetic_batch(ctx: TaskContext, learner: GEPLearner, n: int, seed: int = 0) -> Situation:
    """States on the candidate paths with vehicles scattered around: realistic shapes for timing."""
    rng = np.random.default_rng(seed)
    arrays = learner.arrays
    k = rng.integers(0, arrays.xy.shape[0], n)
    seg = rng.integers(0, int(arrays.n_points.min()) - 2, n)
    xy = arrays.xy.cpu().numpy()[k, seg]
    ego = np.zeros((n, 6), np.float32)
    ego[:, :2] = xy + rng.normal(0, 0.3, (n, 2))
    ego[:, 2] = rng.uniform(0, 8, n)
    ego[:, 4] = arrays.heading.cpu().numpy()[k, seg]
    m = ctx.layout.n_slots
    others = np.zeros((n, m, 4), np.float32)
    others[..., :2] = xy[:, None] + rng.uniform(-30, 30, (n, m, 2))
    others[..., 2] = rng.uniform(0, 8, (n, m))
    others[..., 3] = rng.uniform(-np.pi, np.pi, (n, m))
    return Situation(ego, others, np.tile(ctx.slots.curvature, (n, 1)).astype(np.float32), k, seg)


def time_iterations(
    scenario: Scenario,
    task: str,
    batch: int,
    horizon: int,
    iterations: int,
    compile: bool,
    device: str = "cpu",
    threads: int = 2,
    compile_steps: int | None = None,
    actor_precision: str = "auto",
) -> dict:
    import torch

    torch.set_num_threads(threads)
    overrides = {"batch_size": batch, "horizon": horizon, "compile": compile, "actor_precision": actor_precision}
    if compile_steps is not None:
        overrides["compile_steps"] = compile_steps
    cfg = make_config("quick", overrides)
    ctx = TaskContext(scenario, task, cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, task), cfg, device)
    sit = synthetic_batch(ctx, learner, batch)
    t0 = time.perf_counter()
    learner.update(sit)
    learner.update(sit)
    warm = time.perf_counter() - t0
    samples = []
    for _ in range(iterations):
        t = time.perf_counter()
        learner.update(sit)
        samples.append(time.perf_counter() - t)
    # Forward+backward of the actor MLP alone on batch*horizon rows, to say what dominates.
    obs = torch.randn(batch * horizon, ctx.layout.dim, device=device)
    mlp = []
    for _ in range(max(3, iterations // 2)):
        t = time.perf_counter()
        learner.act(obs).sum().backward()
        mlp.append(time.perf_counter() - t)
    return {
        "batch": batch,
        "horizon": horizon,
        "compile": compile,
        "actor_precision": learner.actor_precision,
        "compile_steps": cfg.compile_steps if compile else None,
        "warmup_s": round(warm, 2),
        "s_per_iteration_p50": round(float(np.median(samples)), 4),
        "s_per_iteration_min": round(float(np.min(samples)), 4),
        "actor_mlp_fwd_bwd_s_p50": round(float(np.median(mlp)), 4),
    }


def time_env(scenario: Scenario, task: str, steps: int) -> dict:
    from .config import EnvSettings
    from .env import SamplingEnv

    cfg = make_config("quick")
    ctx = TaskContext(scenario, task, cfg.encoder)
    learner = GEPLearner(ctx, pregenerated_paths(scenario, task), cfg)
    actor = learner.numpy_actor()
    env = SamplingEnv(ctx, pregenerated_paths(scenario, task), EnvSettings(warm_up_s=60.0), cfg.constraints)
    try:
        env.run(actor, n_steps=50)
        t = time.perf_counter()
        res = env.run(actor, n_steps=steps, noise=0.1)
        dt = time.perf_counter() - t
    finally:
        env.close()
    return {"env_steps": steps, "env_steps_per_s": round(steps / dt, 1), "episodes_ended": len(res)}
