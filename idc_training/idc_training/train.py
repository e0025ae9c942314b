"""The GEP training run: sampling + GEP updates, evaluation, checkpoints, resume, in :class:`.run_loop.RunLoop`.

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
import os
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from idc_control.checkpoint import CheckpointError, contract, load_file, save_checkpoint, save_file
from idc_control.situation import TaskContext
from idc_planning.planner import pregenerated_paths
from idc_planning.scenario import Scenario
from idc_planning.settings import to_mapping

from .buffer import SituationBuffer
from .config import TrainConfig
from .env import SamplingEnv, summarize
from .gep import GEPLearner
from .run_loop import RunLoop

#: The entries of ``state.pt``.
STATE_KEYS = ("learner", "buffer", "rng", "torch_rng", "wall_time_s", "task", "geometry_hash")
#: Iterations between metrics.jsonl lines (the ``*_s_per_it`` timings are means over them).
LOG_EVERY = 20
#: Iterations between refreshes of the numpy copy of the actor that drives the sampling environment.
SAMPLING_POLICY_EVERY = 50
TRAIN_SCALARS = ("J_actor", "J_penalty", "J_critic", "rho", "grad_norm", "lr_actor", "opt_s_per_it")
EVAL_SCALARS = ("success_rate", "collision_rate", "off_road_rate", "red_light_rate", "timeout_rate")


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
    meta.update(
        {
            "training": to_mapping(cfg),
            "iteration": learner.iteration,
            "rho": learner.rho,
            "wall_time_s": wall_s,
            "actor_precision": learner.actor_precision,
        }
    )
    return meta


def train(
    scenario: Scenario,
    task: str,
    cfg: TrainConfig,
    out: Path,
    *,
    seed: int = 0,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    max_wall_s: float | None = None,
    init_from: Path | None = None,
) -> dict:
    """Train (or resume) a task's actor and critic into ``out``; returns the summary.

    ``resume`` continues the run in ``out`` exactly (``state.pt``); ``init_from`` starts from a policy
    checkpoint's weights, rho and iteration with a fresh buffer; ``max_wall_s`` [s] bounds this process's time.
    Under ``torchrun --nproc-per-node N`` every process samples its own SUMO environment (seeded by rank)
    into its own buffer and the gradients are averaged over the group (gloo on CPU, nccl on CUDA); rank 0
    alone writes checkpoints, logs and TensorBoard.
    """
    rank, world = _init_distributed(device)
    if device == "cuda" and world > 1:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    run = _GEPRun(scenario, task, cfg, out, seed + 7919 * rank, device)
    if resume:
        run.resume()
    elif init_from is not None:
        run.init_from(init_from, announce=rank == 0)
    if rank == 0:
        (out / "config.yaml").write_text(yaml.safe_dump(to_mapping(cfg), sort_keys=False))
    run.open_env()
    try:
        with RunLoop(
            out,
            until=cfg.iterations,
            start=run.learner.iteration,
            wall_before_s=run.wall_before_s,
            max_wall_s=max_wall_s,
            checkpoint_every_s=cfg.checkpoint_every_s,
            desc=f"GEP {task}",
            progress=progress,
            rank=rank,
            world=world,
        ) as loop:
            run.start(loop)
            loop.run(run.step, run.checkpoint)
            if loop.primary and cfg.eval_episodes and run.last_eval.get("iteration") != run.learner.iteration:
                run.evaluate()
            summary = run.summary(world)
            loop.write_summary(summary)
    finally:
        run.env.close()
    return summary


class _GEPRun:
    """One GEP run's learner, buffer, RNG and sampling environment, and the step, checkpoint and evaluation
    :class:`RunLoop` calls (:meth:`start` first)."""

    def __init__(self, scenario: Scenario, task: str, cfg: TrainConfig, out: Path, seed: int, device: str) -> None:
        self.scenario, self.task, self.cfg, self.out, self.seed = scenario, task, cfg, out, seed
        self.ctx = TaskContext(scenario, task, cfg.encoder)
        self.paths = pregenerated_paths(scenario, task)
        self.learner = GEPLearner(self.ctx, self.paths, cfg, device, seed)
        self.learner.broadcast_parameters()
        self.buffer = SituationBuffer(cfg.buffer_size, self.ctx.layout.n_slots)
        self.rng = np.random.default_rng(seed)
        self.device = device
        self.wall_before_s = 0.0
        self.last_eval: dict = {}
        self.episodes_done = 0
        self.env_time_s = self.opt_time_s = 0.0  # since the last metrics line
        self._sampling_actor = None

    @property
    def state_path(self) -> Path:
        return self.out / "state.pt"

    def resume(self) -> None:
        """Continue the run in ``out`` from its ``state.pt``: learner, buffer, RNG states and wall time."""
        if not self.state_path.exists():
            raise FileNotFoundError(f"{self.state_path}: nothing to resume")
        try:
            st = read_state(self.state_path, self.device)
        except CheckpointError as exc:
            raise CheckpointError(
                f"{exc}; to continue from the run's policy alone: --init-from {self.out / 'model.pt'}"
            ) from None
        if st["task"] != self.task or st["geometry_hash"] != self.scenario.task_geometry_hash(self.task):
            raise ValueError(f"{self.state_path}: run is for task {st['task']} / geometry {st['geometry_hash']}")
        self.learner.load_state_dict(st["learner"])
        self.buffer.load_state_dict(st["buffer"])
        self.rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        self.wall_before_s = st["wall_time_s"]

    def init_from(self, path: Path, announce: bool = True) -> None:
        """Continue from a policy checkpoint (weights, rho, iteration, wall time; a fresh buffer and optimizer
        state). A scenario changed since (a task gained yield_to, or watches another route) widens the
        observation: the new entries start with zero input weights, so the networks begin as they were trained."""
        from idc_control.checkpoint import load_policy_widened

        policy, added = load_policy_widened(path, self.ctx)
        if added and announce:
            print(f"{path}: {len(added)} new observation entries start at zero weight: {', '.join(added)}")
        self.learner.actor.load_state_dict(policy.actor.state_dict())
        self.learner.critic.load_state_dict(policy.critic.state_dict())
        self.learner.rho = float(policy.meta.get("rho", self.learner.rho))
        self.learner.continue_at(int(policy.meta.get("iteration", 0)))
        self.wall_before_s = float(policy.meta.get("wall_time_s", 0.0))

    def open_env(self) -> None:
        """The SUMO sampling environment, seeded by the run's seed and iteration (a resumed run sees new traffic)."""
        self.env = SamplingEnv(
            self.ctx, self.paths, self.cfg.env, self.cfg.constraints, seed=self.seed + 1000 * self.learner.iteration
        )

    def start(self, loop: RunLoop) -> None:
        """Open the logs in ``loop``'s folder and fill the buffer up to ``initial_env_steps``."""
        self.loop = loop
        self.metrics_log = loop.open_log("metrics.jsonl")
        self.eval_log = loop.open_log("eval.jsonl")
        cfg = self.cfg
        if self.buffer.size < cfg.initial_env_steps:
            self.env.run(
                self.learner.numpy_actor(),
                n_steps=cfg.initial_env_steps - self.buffer.size,
                noise=cfg.env.exploration_noise,
                record=self.buffer.add,
            )

    def step(self, it: int) -> None:
        """GEP iteration ``it``: sample ``env_steps_per_iteration`` with the (periodically refreshed) actor, one
        update; the metrics every :data:`LOG_EVERY`, evaluation and snapshot at their cadence."""
        cfg, learner, loop = self.cfg, self.learner, self.loop
        t0 = time.perf_counter()
        if cfg.env_steps_per_iteration:
            if self._sampling_actor is None or learner.iteration % SAMPLING_POLICY_EVERY == 0:
                self._sampling_actor = learner.numpy_actor()
            self.episodes_done += len(
                self.env.run(
                    self._sampling_actor,
                    n_steps=cfg.env_steps_per_iteration,
                    noise=cfg.env.exploration_noise,
                    record=self.buffer.add,
                )
            )
        t1 = time.perf_counter()
        m = learner.update(self.buffer.sample(cfg.batch_size, self.rng))
        t2 = time.perf_counter()
        self.env_time_s += t1 - t0
        self.opt_time_s += t2 - t1
        if it % LOG_EVERY == 0:
            m.update(
                {
                    "iteration": it,
                    "env_steps": self.env.total_steps,
                    "sampled_episodes": self.episodes_done,
                    "wall_s": loop.wall_s(),
                    "opt_s_per_it": self.opt_time_s / LOG_EVERY,
                    "env_s_per_it": self.env_time_s / LOG_EVERY,
                }
            )
            self.env_time_s = self.opt_time_s = 0.0
            self.metrics_log.write(m)
            loop.scalars("train", {k: m[k] for k in TRAIN_SCALARS}, it)
            loop.show(
                J_a=f"{m['J_actor']:.3g}",
                J_p=f"{m['J_penalty']:.3g}",
                J_c=f"{m['J_critic']:.3g}",
                rho=f"{m['rho']:.3g}",
            )
        if loop.primary and cfg.eval_episodes and it % cfg.eval_every == 0:
            e = self.evaluate()
            loop.note(
                f"iteration {it}: eval " + json.dumps({k: round(v, 3) for k, v in e.items() if isinstance(v, float)})
            )
        if loop.primary and cfg.snapshot_every and it % cfg.snapshot_every == 0:
            self.save_policy(self.out / "snapshots" / f"model_{it:06d}.pt", loop.wall_s())

    def save_policy(self, path: Path, wall_s: float) -> None:
        """The policy checkpoint (train/serve contract) at ``path``; ``wall_s``: the run's wall time [s]."""
        save_checkpoint(path, self.learner.actor, self.learner.critic, _meta(self.ctx, self.learner, self.cfg, wall_s))

    def checkpoint(self) -> None:
        """``model.pt`` and ``state.pt`` (everything :meth:`resume` needs)."""
        wall = self.loop.wall_s()
        self.save_policy(self.out / "model.pt", wall)
        save_file(
            self.state_path,
            {
                "learner": self.learner.state_dict(),
                "buffer": self.buffer.state_dict(),
                "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "wall_time_s": wall,
                "task": self.task,
                "geometry_hash": self.scenario.task_geometry_hash(self.task),
            },
        )

    def evaluate(self) -> dict:
        """``eval_episodes`` closed-loop episodes of the deterministic actor, to eval.jsonl and TensorBoard."""
        res = self.env.run(self.learner.numpy_actor(), n_episodes=self.cfg.eval_episodes)
        summ = summarize(res)
        summ.update(
            {"outcomes": [r.outcome for r in res], "iteration": self.learner.iteration, "wall_s": self.loop.wall_s()}
        )
        self.eval_log.write(summ)
        self.loop.scalars("eval", {k: summ[k] for k in EVAL_SCALARS}, self.learner.iteration)
        self.last_eval = summ
        return summ

    def summary(self, world: int) -> dict:
        learner = self.learner
        return {
            "task": self.task,
            "scenario": self.scenario.name,
            "iterations": learner.iteration,
            "wall_time_s": self.loop.wall_s(),
            "env_steps": self.env.total_steps,
            "actor_precision": learner.actor_precision,
            "final": _last_metrics(self.out),
            "evaluation": self.last_eval,
            "world_size": world,
            "actor_checksum": learner.parameter_checksum(),
        }


def _init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size); joins the torchrun group when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return torch.distributed.get_rank(), world


def _last_metrics(out: Path) -> dict:
    lines = (out / "metrics.jsonl").read_text().splitlines() if (out / "metrics.jsonl").exists() else []
    return json.loads(lines[-1]) if lines else {}
