"""The training run: sampling + GEP updates, progress bar, TensorBoard, evaluation, checkpoints, resume.

Run folder layout::

    DIR/config.yaml        the validated TrainConfig
    DIR/model.pt           latest policy checkpoint (train/serve contract; what the tracker loads)
    DIR/snapshots/         model_<iteration>.pt every ``snapshot_every`` iterations (when set)
    DIR/state.pt           everything needed to resume exactly (optimizers, rho, buffer, RNG states)
    DIR/metrics.jsonl      one line per logged iteration; DIR/eval.jsonl per evaluation
    DIR/summary.json       final numbers
    DIR/tb/                TensorBoard scalars
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from idc_control.checkpoint import CheckpointError, contract, load_file, save_checkpoint, save_file
from idc_control.situation import TaskContext
from idc_planning.planner import pregenerated_paths
from idc_planning.scenario import Scenario
from idc_planning.settings import to_mapping

from .buffer import SituationBuffer
from .config import TrainConfig
from .env import SamplingEnv, summarize
from .gep import GEPLearner


#: The entries of ``state.pt``.
STATE_KEYS = ("learner", "buffer", "rng", "torch_rng", "wall_time_s", "task", "geometry_hash")


def read_state(path: str | Path, device: str | torch.device = "cpu") -> dict:
    """The training state ``state.pt`` of a run folder (:data:`STATE_KEYS`), read without running code from it
    (:func:`~idc_control.checkpoint.load_file`): learner and optimizer tensors on ``device``, the buffer's arrays
    as numpy, the torch RNG state on the CPU. :class:`CheckpointError` names the file and what is wrong."""
    st = load_file(path, "training state", map_location=device)
    missing = [k for k in STATE_KEYS if k not in st]
    if missing:
        raise CheckpointError(f"{path}: not a training state (it lacks {', '.join(missing)})")
    if not isinstance(st["buffer"], dict) or not isinstance(st["torch_rng"], torch.Tensor):
        raise CheckpointError(f"{path}: not a training state (buffer or torch_rng of the wrong kind)")
    buffer = {k: v.cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in st["buffer"].items()}
    return {**st, "buffer": buffer, "torch_rng": st["torch_rng"].cpu()}


def _meta(ctx: TaskContext, learner: GEPLearner, cfg: TrainConfig, wall_s: float) -> dict:
    meta = contract(ctx, cfg.hidden, learner.model.scaling)
    meta.update({"training": to_mapping(cfg), "iteration": learner.iteration, "rho": learner.rho,
                 "wall_time_s": wall_s, "actor_precision": learner.actor_precision})
    return meta


def train(scenario: Scenario, task: str, cfg: TrainConfig, out: Path, *, seed: int = 0, device: str = "cpu",
          resume: bool = False, progress: bool = True, max_wall_s: float | None = None,
          init_from: Path | None = None) -> dict:
    """Train (or resume) a task's actor and critic into ``out``; returns the summary.

    Under ``torchrun --nproc-per-node N`` every process samples its own SUMO environment (seeded by rank)
    into its own buffer and the gradients are averaged over the group (gloo on CPU, nccl on CUDA); rank 0
    alone writes checkpoints, logs and TensorBoard.
    """
    rank, world = _init_distributed(device)
    if device == "cuda" and world > 1:
        import os

        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    seed = seed + 7919 * rank
    progress = progress and rank == 0
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    ctx = TaskContext(scenario, task, cfg.encoder)
    paths = pregenerated_paths(scenario, task)
    learner = GEPLearner(ctx, paths, cfg, device, seed)
    learner.broadcast_parameters()
    buffer = SituationBuffer(cfg.buffer_size, ctx.layout.n_slots)
    rng = np.random.default_rng(seed)
    wall_before = 0.0
    state_path = out / "state.pt"
    if resume:
        if not state_path.exists():
            raise FileNotFoundError(f"{state_path}: nothing to resume")
        try:
            st = read_state(state_path, device)
        except CheckpointError as exc:
            raise CheckpointError(f"{exc}; to continue from the run's policy alone: --init-from {out / 'model.pt'}"
                                  ) from None
        if st["task"] != task or st["geometry_hash"] != scenario.task_geometry_hash(task):
            raise ValueError(f"{state_path}: run is for task {st['task']} / geometry {st['geometry_hash']}")
        learner.load_state_dict(st["learner"])
        buffer.load_state_dict(st["buffer"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        wall_before = st["wall_time_s"]
    elif init_from is not None:
        # Continue from a shipped checkpoint (weights, rho, iteration; a fresh buffer and optimizer state).
        from idc_control.checkpoint import load_policy_widened

        # the scenario may have changed since (a task gained yield_to, or watches another route): the new
        # observation entries start with zero input weights, so the networks begin as they were trained
        policy, added = load_policy_widened(init_from, ctx)
        if added and rank == 0:
            print(f"{init_from}: {len(added)} new observation entries start at zero weight: {', '.join(added)}")
        learner.actor.load_state_dict(policy.actor.state_dict())
        learner.critic.load_state_dict(policy.critic.state_dict())
        learner.rho = float(policy.meta.get("rho", learner.rho))
        learner.continue_at(int(policy.meta.get("iteration", 0)))
        wall_before = float(policy.meta.get("wall_time_s", 0.0))
    if rank == 0:
        (out / "config.yaml").write_text(yaml.safe_dump(to_mapping(cfg), sort_keys=False))

    env = SamplingEnv(ctx, paths, cfg.env, cfg.constraints, seed=seed + 1000 * learner.iteration)
    writer = SummaryWriter(str(out / "tb")) if rank == 0 else _NullWriter()
    t_start = time.perf_counter()
    last_ckpt = t_start
    metrics_f = (out / "metrics.jsonl").open("a") if rank == 0 else _NullFile()
    eval_f = (out / "eval.jsonl").open("a") if rank == 0 else _NullFile()
    episodes_done = 0

    def policy_fn():
        a = learner.numpy_actor()
        return lambda obs: a(obs)

    def save_policy(path: Path) -> float:
        """The policy checkpoint (train/serve contract) at ``path``; returns the run's wall time [s]."""
        wall = wall_before + time.perf_counter() - t_start
        save_checkpoint(path, learner.actor, learner.critic, _meta(ctx, learner, cfg, wall))
        return wall

    def checkpoint() -> None:
        if rank != 0:
            return
        wall = save_policy(out / "model.pt")
        save_file(state_path, {"learner": learner.state_dict(), "buffer": buffer.state_dict(),
                               "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                               "wall_time_s": wall, "task": task, "geometry_hash": scenario.task_geometry_hash(task)})

    def evaluate() -> dict:
        res = env.run(policy_fn(), n_episodes=cfg.eval_episodes)
        summ = summarize(res)
        summ["outcomes"] = [r.outcome for r in res]
        summ["iteration"] = learner.iteration
        summ["wall_s"] = wall_before + time.perf_counter() - t_start
        eval_f.write(json.dumps(summ) + "\n")
        eval_f.flush()
        for k in ("success_rate", "collision_rate", "off_road_rate", "red_light_rate", "timeout_rate"):
            writer.add_scalar(f"eval/{k}", summ[k], learner.iteration)
        return summ

    if buffer.size < cfg.initial_env_steps:
        env.run(policy_fn(), n_steps=cfg.initial_env_steps - buffer.size, noise=cfg.env.exploration_noise,
                record=buffer.add)
    last_eval: dict = {}
    bar = tqdm(total=cfg.iterations, initial=learner.iteration, disable=not progress, dynamic_ncols=True,
               desc=f"GEP {task}")
    env_time = opt_time = 0.0
    actor_np = None
    stop = _StopOnSigterm()
    try:
        while learner.iteration < cfg.iterations:
            late = max_wall_s is not None and time.perf_counter() - t_start > max_wall_s
            if _stop_requested(late or stop.requested, world):
                break
            t0 = time.perf_counter()
            if cfg.env_steps_per_iteration:
                if actor_np is None or learner.iteration % 50 == 0:  # refresh the sampling policy
                    actor_np = learner.numpy_actor()
                episodes_done += len(env.run(actor_np, n_steps=cfg.env_steps_per_iteration,
                                           noise=cfg.env.exploration_noise, record=buffer.add))
            t1 = time.perf_counter()
            m = learner.update(buffer.sample(cfg.batch_size, rng))
            t2 = time.perf_counter()
            env_time += t1 - t0
            opt_time += t2 - t1
            it = learner.iteration
            if it % 20 == 0:
                m.update({"iteration": it, "env_steps": env.total_steps, "sampled_episodes": episodes_done,
                          "wall_s": wall_before + t2 - t_start,
                          "opt_s_per_it": opt_time / 20, "env_s_per_it": env_time / 20})
                env_time = opt_time = 0.0
                metrics_f.write(json.dumps(m) + "\n")
                metrics_f.flush()
                for k in ("J_actor", "J_penalty", "J_critic", "rho", "grad_norm", "lr_actor", "opt_s_per_it"):
                    writer.add_scalar(f"train/{k}", m[k], it)
                bar.set_postfix(J_a=f"{m['J_actor']:.3g}", J_p=f"{m['J_penalty']:.3g}", J_c=f"{m['J_critic']:.3g}",
                                rho=f"{m['rho']:.3g}")
            bar.update(1)
            if cfg.eval_episodes and it % cfg.eval_every == 0 and rank == 0:
                last_eval = evaluate()
                bar.write(f"iteration {it}: eval " + json.dumps(
                    {k: round(v, 3) for k, v in last_eval.items() if isinstance(v, float)}))
            if rank == 0 and cfg.snapshot_every and it % cfg.snapshot_every == 0:
                save_policy(out / "snapshots" / f"model_{it:06d}.pt")
            if rank == 0 and time.perf_counter() - last_ckpt > cfg.checkpoint_every_s:
                checkpoint()
                last_ckpt = time.perf_counter()
    finally:
        stop.restore()
        bar.close()
        checkpoint()
    if rank == 0 and cfg.eval_episodes and (not last_eval or last_eval.get("iteration") != learner.iteration):
        last_eval = evaluate()
    wall = wall_before + time.perf_counter() - t_start
    metrics_f.close()
    summary = {"task": task, "scenario": scenario.name, "iterations": learner.iteration, "wall_time_s": wall,
               "env_steps": env.total_steps, "actor_precision": learner.actor_precision,
               "final": _last_metrics(out), "evaluation": last_eval}
    summary["world_size"] = world
    summary["actor_checksum"] = learner.parameter_checksum()
    if rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    else:
        (out / f"rank{rank}.json").write_text(json.dumps(summary, indent=2))
    env.close()
    writer.close()
    eval_f.close()
    return summary


def _init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size); joins the torchrun group when WORLD_SIZE > 1."""
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return torch.distributed.get_rank(), world


class _StopOnSigterm:
    """SIGTERM (a scheduler, ``kill``, a session ending) asks the loop to stop after this iteration, so the run
    ends with a checkpoint to ``--resume`` from instead of losing the minutes since the last one."""

    def __init__(self) -> None:
        import signal
        import threading

        self.requested = False
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._on_term)

    def _on_term(self, signum, frame) -> None:
        self.requested = True

    def restore(self) -> None:
        import signal

        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
            self._old = None


def _stop_requested(local: bool, world: int) -> bool:
    """Every rank stops at the same iteration: any rank's wish to stop is shared."""
    if world <= 1:
        return local
    flag = torch.tensor([1.0 if local else 0.0])
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return bool(flag.item() > 0)


class _NullWriter:
    def add_scalar(self, *a, **k) -> None:
        pass

    def close(self) -> None:
        pass


class _NullFile:
    def write(self, *_a) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def _last_metrics(out: Path) -> dict:
    lines = (out / "metrics.jsonl").read_text().splitlines() if (out / "metrics.jsonl").exists() else []
    return json.loads(lines[-1]) if lines else {}
