"""GEP, the generalized exterior point method (seed paper Algorithm 2): model-based actor-critic updates.

From a batch of buffer situations, the actor is rolled T steps through the system model; the actor
minimises ``J_actor + rho * J_penalty``, the critic is regressed on the same rollout's cost, and rho is
amplified by c every m iterations. Runs on any torch device.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from typing import Sequence

import numpy as np
import torch

from idc_control.cost import CostWeights
from idc_control.model import SystemModel
from idc_control.networks import Actor, Critic, NumpyMLP
from idc_control.situation import Situation, TaskContext
from idc_control.encoder import encode
from idc_planning.path import Path, stack_paths

from .config import TrainConfig


def frozen_columns(names: Sequence[str], frozen: Sequence[str]) -> list[int]:
    """Indices of the observation entries ``frozen`` names: an entry (``lu0.x``), a slot (``lu0``) or an
    interested route (``lu``, every slot of it). ``ValueError`` naming an item that matches nothing."""
    slot = [n.split(".")[0] for n in names]
    route = [s.rstrip("0123456789") for s in slot]
    cols: set[int] = set()
    for item in frozen:
        hit = [i for i in range(len(names)) if item in (names[i], slot[i], route[i])]
        if not hit:
            raise ValueError(
                f"frozen_inputs: {item!r} names no observation entry, slot or route of this task "
                f"(slots: {', '.join(dict.fromkeys(slot))})"
            )
        cols.update(hit)
    return sorted(cols)


def _linear(start: float, end: float, total: int):
    """LambdaLR factor of a rate going linearly from ``start`` to ``end`` over ``total`` iterations; a start of 0
    keeps the rate at 0 (the network is frozen: ``critic_lr: [0, 0]`` continues an actor against a fixed critic)."""
    if start == 0.0:
        return lambda it: 1.0
    return lambda it: (start + (end - start) * min(it, total) / total) / start


def resolve_actor_precision(precision: str, device: torch.device) -> str:
    """``float32`` or ``bfloat16`` for a config's ``actor_precision`` on ``device``: ``auto`` is bfloat16 where
    the hardware computes it natively (a CUDA device that supports it; a CPU with AVX512_BF16 or AMX tiles),
    float32 elsewhere."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        native = torch.cuda.is_bf16_supported()
    else:
        native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return "bfloat16" if native else "float32"


class GEPLearner:
    def __init__(
        self, ctx: TaskContext, paths: Sequence[Path], cfg: TrainConfig, device: str = "cpu", seed: int = 0
    ) -> None:
        torch.manual_seed(seed)
        self.ctx, self.cfg, self.device = ctx, cfg, torch.device(device)
        arrays = stack_paths(paths)
        self.arrays = arrays.to(
            lambda a: torch.as_tensor(a, device=self.device, dtype=torch.float32 if a.dtype.kind == "f" else torch.long)
        )
        weights = replace(CostWeights.preset(cfg.cost_preset), w_alat=cfg.lateral_accel_weight)
        self.model = SystemModel(
            ctx,
            self.arrays,
            weights=weights,
            constraints=cfg.constraints,
            own_route_decel_mps2=cfg.own_route_decel_mps2,
            priority_accel_mps2=cfg.priority_accel_mps2,
        )
        self.actor = Actor(ctx.layout.dim, cfg.hidden).to(self.device)
        self.critic = Critic(ctx.layout.dim, cfg.hidden).to(self.device)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr[0], betas=(0.9, 0.999))
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr[0], betas=(0.9, 0.999))
        self.sched_actor = torch.optim.lr_scheduler.LambdaLR(self.opt_actor, _linear(*cfg.actor_lr, cfg.iterations))
        self.sched_critic = torch.optim.lr_scheduler.LambdaLR(self.opt_critic, _linear(*cfg.critic_lr, cfg.iterations))
        self.rho = cfg.rho_init
        self.iteration = 0
        self._compiled = None
        self.actor_precision = resolve_actor_precision(cfg.actor_precision, self.device)
        self._bf16 = self.actor_precision == "bfloat16"
        self.frozen = torch.as_tensor(
            frozen_columns(ctx.layout.names, cfg.frozen_inputs), dtype=torch.long, device=self.device
        )

    def continue_at(self, iteration: int) -> None:
        """Start counting at ``iteration`` (a run initialised from a checkpoint): the learning rates take the
        schedule's value there. The schedules are stepped before any optimizer step, on purpose, so torch's
        warning about that order is silenced here."""
        self.iteration = int(iteration)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)` before")
            for sched in (self.sched_actor, self.sched_critic):
                sched.last_epoch = self.iteration - 1
                sched.step()  # sets last_epoch to the iteration and the optimizer's lr to the schedule's

    def to_torch(self, s: Situation) -> Situation:
        f = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=self.device)  # noqa: E731
        i = lambda a: torch.as_tensor(np.asarray(a, np.int64), device=self.device)  # noqa: E731
        return Situation(f(s.ego), f(s.others), f(s.curvature), i(s.path_index), i(s.segment))

    def _steps(self, n: int, ego, others, curvature, path_index, segment):
        """Roll the actor ``n`` steps: (obs of the first step, summed stage cost, summed penalty, and the state
        after the last step). Tensors in, tensors out, the step count a Python int: one torch.compile graph
        per distinct ``n``."""
        obs0 = j_cost = j_pen = None
        for _ in range(n):
            sit = Situation(ego, others, curvature, path_index, segment)
            ref = self.model.ref(sit)
            obs = encode(self.ctx, sit, self.arrays, ref)
            u = self.model.scaling.to_physical(self.act(obs))
            t = self.model.terms(sit, u, ref)
            nxt = self.model.step(sit, u)
            ego, others, segment = nxt.ego, nxt.others, nxt.segment
            pen = t.veh_penalty + t.road_penalty
            if obs0 is None:
                obs0, j_cost, j_pen = obs, t.cost, pen
            else:
                j_cost, j_pen = j_cost + t.cost, j_pen + pen
        return obs0, j_cost, j_pen, ego, others, segment

    def act(self, obs):
        """The actor's normalized action (float32) on ``obs``, its products in ``cfg.actor_precision``."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._bf16):
            a = self.actor(obs)
        return a.float()

    def rollout(self, sit: Situation):
        """(obs0, J_cost (B,), J_penalty (B,)) of rolling the actor ``horizon`` steps from ``sit``.

        The horizon is cut into chunks of ``compile_steps`` steps; compiled, each chunk is one graph (forward
        and backward) with the actor inside (timings: the setting's doc in :class:`TrainConfig`)."""
        if self._compiled is None:
            self._compiled = torch.compile(self._steps, dynamic=False) if self.cfg.compile else self._steps
        chunk = self.cfg.compile_steps
        ego, others, curv, pi, seg = sit.ego, sit.others, sit.curvature, sit.path_index, sit.segment
        obs0 = j_cost = j_pen = None
        for start in range(0, self.cfg.horizon, chunk):
            n = min(chunk, self.cfg.horizon - start)
            obs, cost, pen, ego, others, seg = self._compiled(n, ego, others, curv, pi, seg)
            if obs0 is None:
                obs0, j_cost, j_pen = obs, cost, pen
            else:
                j_cost, j_pen = j_cost + cost, j_pen + pen
        return obs0, j_cost, j_pen

    def update(self, batch: Situation) -> dict[str, float]:
        """One GEP iteration on a numpy batch; returns the losses."""
        cfg = self.cfg
        if self.iteration > 0 and self.iteration % cfg.rho_interval == 0:
            self.rho = min(self.rho * cfg.rho_amplifier, cfg.rho_max)
        sit = self.to_torch(batch)
        obs0, j_cost, j_pen = self.rollout(sit)
        j_actor = j_cost.mean()
        j_penalty = j_pen.mean()
        loss = j_actor + self.rho * j_penalty
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        self._freeze_inputs(self.actor)
        self._all_reduce(self.actor)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
        self.opt_actor.step()
        self.sched_actor.step()

        target = (j_cost + (self.rho * j_pen if cfg.critic_includes_penalty else 0.0)).detach()
        value = self.critic(obs0.detach())
        j_critic = ((value - target) ** 2).mean()
        self.opt_critic.zero_grad(set_to_none=True)
        j_critic.backward()
        self._freeze_inputs(self.critic)
        self._all_reduce(self.critic)
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_clip)
        self.opt_critic.step()
        self.sched_critic.step()
        self.iteration += 1
        return {
            "J_actor": j_actor.item(),
            "J_penalty": j_penalty.item(),
            "J_critic": j_critic.item(),
            "rho": float(self.rho),
            "grad_norm": float(grad_norm),
            "lr_actor": self.opt_actor.param_groups[0]["lr"],
        }

    def _freeze_inputs(self, module: torch.nn.Module) -> None:
        """No gradient on the input weights of the frozen observation entries (``cfg.frozen_inputs``); Adam
        then leaves them exactly as they are."""
        if len(self.frozen):
            module.net[0].weight.grad[:, self.frozen] = 0.0

    def _all_reduce(self, module: torch.nn.Module) -> None:
        """Average gradients over the data-parallel group (torch.distributed), if one is running."""
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return
        world = torch.distributed.get_world_size()
        grads = [p.grad for p in module.parameters() if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= world
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset : offset + n].view_as(g))
            offset += n

    def broadcast_parameters(self) -> None:
        """Start every data-parallel learner from rank 0's weights."""
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            for module in (self.actor, self.critic):
                for p in module.parameters():
                    torch.distributed.broadcast(p.data, 0)

    def parameter_checksum(self) -> float:
        return float(sum(p.detach().double().sum() for p in self.actor.parameters()))

    def numpy_actor(self) -> NumpyMLP:
        return NumpyMLP(self.actor.net, "tanh")

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "sched_actor": self.sched_actor.state_dict(),
            "sched_critic": self.sched_critic.state_dict(),
            "rho": self.rho,
            "iteration": self.iteration,
        }

    def load_state_dict(self, d: dict) -> None:
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.opt_actor.load_state_dict(d["opt_actor"])
        self.opt_critic.load_state_dict(d["opt_critic"])
        self.rho = d["rho"]
        # The learning-rate schedules follow from the config and the iteration alone, so they are rebuilt rather
        # than loaded: a run resumed with new ``actor_lr`` / ``critic_lr`` uses them (the saved base rates used to
        # win), an unchanged config resumes at exactly the saved rates.
        for opt, (start, _) in ((self.opt_actor, self.cfg.actor_lr), (self.opt_critic, self.cfg.critic_lr)):
            for group in opt.param_groups:
                group["initial_lr"] = start
        self.continue_at(d["iteration"])
