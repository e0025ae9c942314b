"""Model-free RL baseline of the paper's Table IV: soft actor-critic (SAC) with the sparse reward.

``python -m idc_training train-sac --task left --out runs/sac_left --minutes 12``

The agent sees the IDC observation (:func:`encode`, the same encoder and layout as IDC) of the candidate
path the ego starts on and acts with the same normalized action in [-1, 1]^2 (front-wheel angle,
acceleration; :class:`ActionScaling`). It learns from SUMO episodes of :class:`SamplingEnv` alone: no
model, no constraint penalty, no shield. The reward is the paper's sparse one (:func:`sparse_reward`):
+100 for passing the junction, -100 for a collision, leaving the road or entering on red, 0 otherwise;
``step_cost`` (default 0) is an optional small time cost per step. A timeout is a truncation (the
critic bootstraps through it), every other outcome is terminal.

SAC (Haarnoja et al. 2018, "automatic entropy adjustment" version): twin Q critics with Polyak-averaged
target copies, the clipped double-Q target, a tanh-squashed Gaussian actor and a temperature alpha
tuned to a target entropy of -|A|. Networks are :func:`idc_control.networks.mlp` (2 x 256 ELU as IDC's).

Run folder: ``model.pt`` (the checkpoint ``evaluate --controller sac`` loads: the IDC train/serve contract
of :func:`idc_control.checkpoint.contract` plus ``algorithm: sac``), ``summary.json``, ``metrics.jsonl``,
``episodes.jsonl`` and TensorBoard scalars in ``tb/``. SIGTERM, ``--minutes`` or ``--steps`` end the
run with a checkpoint.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from idc_control.checkpoint import (
    CheckpointError,
    check_contract,
    contract,
    fill_modules,
    read_checkpoint,
    save_checkpoint,
)
from idc_control.inputs import read_vehicles
from idc_control.networks import NumpyMLP, mlp
from idc_control.situation import EncoderSettings, Situation, TaskContext, VehicleArrays, build_situation
from idc_control.encoder import encode
from idc_control.tracker import Decision, encoder_settings_of
from idc_control.vehicle import ActionScaling, ego_step
from idc_planning.path import Path as CandidatePath
from idc_planning.path import nearest_in_window, stack_paths
from idc_planning.settings import from_mapping, setting, to_mapping

from .config import EnvSettings

if TYPE_CHECKING:
    from .env import SamplingEnv
    from .run_loop import RunLoop

ALGORITHM = "sac"
#: Outcomes that end an episode for the agent (no bootstrapping); "timeout" is a truncation.
TERMINAL = ("passed", "collision", "off_road", "red_light")
FAILURES = ("collision", "off_road", "red_light")


@dataclass(frozen=True)
class SACSettings:
    """SAC hyper-parameters (defaults: Haarnoja et al. 2018, networks as the paper's Table III)."""

    steps: int = setting(1_000_000, ge=1, doc="environment steps (the run also stops at --minutes)")
    hidden: tuple[int, ...] = setting((256, 256), doc="hidden layer sizes of actor and critics (ELU)")
    gamma: float = setting(0.99, gt=0.0, lt=1.0, doc="discount per 0.1 s step")
    tau: float = setting(0.005, gt=0.0, le=1.0, doc="Polyak factor of the target critics")
    actor_lr: float = setting(3e-4, gt=0.0, doc="actor learning rate (Adam)")
    critic_lr: float = setting(3e-4, gt=0.0, doc="critic learning rate (Adam)")
    alpha_lr: float = setting(3e-4, gt=0.0, doc="temperature learning rate (Adam)")
    alpha_init: float = setting(0.2, gt=0.0, doc="initial entropy temperature")
    target_entropy: float | None = setting(None, doc="entropy target (default: -action dimension = -2)")
    batch_size: int = setting(256, ge=8, doc="transitions per update")
    buffer_size: int = setting(300_000, ge=100, doc="replay buffer capacity [transitions]")
    start_steps: int = setting(2000, ge=0, doc="uniform random actions for this many first steps")
    update_after: int = setting(1000, ge=1, doc="first update after this many steps")
    update_every: int = setting(2, ge=1, doc="environment steps between update rounds")
    updates_per_round: int = setting(
        1,
        ge=1,
        doc="updates per round. Default 1 every 2 steps: on one CPU thread an update of the 2 x 256 "
        "networks at batch 256 takes ~30 ms and an environment step ~2 ms, so a 12-minute run gets "
        "~2x the experience of the usual 1 update per step for the same number of updates",
    )
    log_std_bounds: tuple[float, float] = setting((-5.0, 2.0), doc="clamp of the actor's log std")
    grad_clip: float = setting(10.0, gt=0.0, doc="gradient norm clip of every network")
    reward_pass: float = setting(100.0, doc="reward for passing the junction (paper: +100)")
    reward_fail: float = setting(-100.0, doc="reward for a collision, leaving the road, entering on red (paper: -100)")
    step_cost: float = setting(0.0, ge=0.0, doc="time cost subtracted every step (0: the paper's sparse reward)")
    recent_episodes: int = setting(50, ge=1, doc="success/collision rates are over this many last episodes")
    log_every: int = setting(500, ge=1, doc="metrics.jsonl / TensorBoard every this many steps")
    checkpoint_every_s: float = setting(120.0, gt=0.0, doc="checkpoint period [s wall time]")
    threads: int = setting(1, ge=1, doc="torch intra-op threads")
    env: EnvSettings = setting(
        EnvSettings(start_in_junction_fraction=0.25, max_episode_steps=400),
        doc="sampling environment: as GEP's (a quarter of the starts inside the junction), episodes cut at 40 s "
        "(a truncation, not a terminal state) so that a policy that stands still sees new starts",
    )
    encoder: EncoderSettings = setting(EncoderSettings())


def sparse_reward(outcome: str | None, settings: SACSettings = SACSettings()) -> float:
    """The paper's sparse reward of one step whose result is ``outcome`` (None: the episode goes on)."""
    if outcome == "passed":
        r = settings.reward_pass
    elif outcome in FAILURES:
        r = settings.reward_fail
    elif outcome is None or outcome == "timeout":
        r = 0.0
    else:
        raise ValueError(f"unknown outcome {outcome!r}")
    return r - settings.step_cost


# --------------------------------------------------------------------------------------------- networks
class SquashedGaussianActor(nn.Module):
    """Observation -> tanh-squashed Gaussian over the normalized action; outputs [mean (2), log std (2)]."""

    def __init__(
        self, obs_dim: int, hidden: Sequence[int] = (256, 256), log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 4, hidden, out_gain=0.01)
        self.log_std_bounds = log_std_bounds

    def forward(self, obs: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(action in (-1, 1)^2, its log-probability) with the reparameterization trick."""
        mean, log_std = self.net(obs).chunk(2, -1)
        log_std = log_std.clamp(*self.log_std_bounds)
        u = mean if deterministic else mean + log_std.exp() * torch.randn_like(mean)
        # log N(u) - log|d tanh/du|, the latter as 2 (log 2 - u - softplus(-2u)) (numerically stable)
        logp = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), logp

    def numpy_mean(self) -> NumpyMLP:
        """The deterministic policy tanh(mean) for the 10 Hz loop (numpy, no torch dispatch)."""
        f = NumpyMLP(self.net, "tanh")
        w, b = f.layers[-1]
        f.layers[-1] = (np.ascontiguousarray(w[:, :2]), b[:2].copy())  # the mean half of the output layer
        return f


class TwinQ(nn.Module):
    """Two Q critics Q(obs, action) (clipped double Q)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + 2, 1, hidden), mlp(obs_dim + 2, 1, hidden)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class ReplayBuffer:
    """Ring buffer of transitions (obs, action, reward, next obs, done) as float32 arrays."""

    def __init__(self, capacity: int, obs_dim: int) -> None:
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, 2), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.pos
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.done[i] = done
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, n)
        return {k: torch.from_numpy(getattr(self, k)[idx]) for k in ("obs", "action", "reward", "next_obs", "done")}


class SACLearner:
    """Networks, optimizers and the SAC update on a batch of transitions (all vectorized over the batch)."""

    def __init__(self, obs_dim: int, settings: SACSettings = SACSettings(), seed: int = 0) -> None:
        torch.manual_seed(seed)
        s = self.settings = settings
        self.actor = SquashedGaussianActor(obs_dim, s.hidden, s.log_std_bounds)
        self.critic = TwinQ(obs_dim, s.hidden)
        self.critic_target = TwinQ(obs_dim, s.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(s.alpha_init), requires_grad=True)
        self.target_entropy = -2.0 if s.target_entropy is None else s.target_entropy
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=s.actor_lr)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=s.critic_lr)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=s.alpha_lr)
        self._params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.updates = 0

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def critic_loss(self, b: Mapping[str, torch.Tensor]) -> torch.Tensor:
        with torch.no_grad():
            a2, logp2 = self.actor(b["next_obs"])
            q1t, q2t = self.critic_target(b["next_obs"], a2)
            v2 = torch.min(q1t, q2t) - self.log_alpha.exp() * logp2
            y = b["reward"] + self.settings.gamma * (1.0 - b["done"]) * v2
        q1, q2 = self.critic(b["obs"], b["action"])
        return nn.functional.mse_loss(q1, y) + nn.functional.mse_loss(q2, y)

    def update(self, b: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """One SAC step: critics, actor, temperature, Polyak targets. Returns the losses."""
        s = self.settings
        lc = self.critic_loss(b)
        self.opt_critic.zero_grad(set_to_none=True)
        lc.backward()
        nn.utils.clip_grad_norm_(self._params, s.grad_clip)
        self.opt_critic.step()

        self.critic.requires_grad_(False)
        a, logp = self.actor(b["obs"])
        q1, q2 = self.critic(b["obs"], a)
        alpha = self.log_alpha.exp().detach()
        la = (alpha * logp - torch.min(q1, q2)).mean()
        self.opt_actor.zero_grad(set_to_none=True)
        la.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), s.grad_clip)
        self.opt_actor.step()
        self.critic.requires_grad_(True)

        lt = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt_alpha.zero_grad(set_to_none=True)
        lt.backward()
        self.opt_alpha.step()

        with torch.no_grad():  # target <- (1 - tau) target + tau critic, all tensors at once
            torch._foreach_lerp_(self._target_params, self._params, s.tau)
        self.updates += 1
        return {
            "loss_critic": lc.item(),
            "loss_actor": la.item(),
            "loss_alpha": lt.item(),
            "alpha": self.alpha,
            "entropy": -logp.mean().item(),
            "q_mean": torch.min(q1, q2).mean().item(),
        }

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        with torch.no_grad():
            a, _ = self.actor(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic)
        return a[0].numpy().astype(np.float64)


# --------------------------------------------------------------------------------------------- checkpoint
def sac_meta(ctx: TaskContext, settings: SACSettings, **extra) -> dict:
    """The IDC train/serve contract plus the SAC algorithm tag and settings."""
    meta = contract(ctx, settings.hidden, ActionScaling.from_vehicle(ctx.vehicle))
    meta.update({"algorithm": ALGORITHM, "training": to_mapping(settings), **extra})
    return meta


def save_sac(path: Path, learner: SACLearner, meta: dict) -> None:
    save_checkpoint(path, learner.actor, learner.critic, meta)


@dataclass
class SACPolicy:
    actor: SquashedGaussianActor
    critic: TwinQ
    meta: dict


def load_sac(path: str | Path, scenario, task: str) -> tuple[TaskContext, SACPolicy]:
    """Load a SAC checkpoint for ``task`` of ``scenario``; :class:`CheckpointError` names what does not fit."""
    data = read_checkpoint(path)
    meta = data["meta"]
    if meta.get("algorithm") != ALGORITHM:
        raise CheckpointError(
            f"{path}: not a SAC checkpoint (algorithm {meta.get('algorithm', 'gep (IDC)')!r}); "
            f"train one with `python -m idc_training train-sac` or pass --controller idc"
        )
    ctx = TaskContext(scenario, task, encoder_settings_of(meta, str(path)))
    check_contract(meta, ctx, str(path))
    hidden = tuple(meta["hidden"])
    actor, critic = SquashedGaussianActor(ctx.layout.dim, hidden), TwinQ(ctx.layout.dim, hidden)
    fill_modules(path, data, {"actor": actor, "critic": critic})
    return ctx, SACPolicy(actor, critic, meta)


# --------------------------------------------------------------------------------------------- controller
class SACController:
    """The SAC baseline behind the tracker's interface (``set_candidates``, ``step`` -> Decision).

    At the first cycle after ``set_candidates`` it takes the candidate its critic values highest (max over
    paths of min(Q1, Q2) at the deterministic action) and follows that path for the episode, as it was
    trained (one path per episode); ``Decision.values`` is -min Q of every candidate (lower is better, as
    IDC's cost-to-go). The command is tanh(mean) scaled to physical units: no shield (status "disabled").
    """

    def __init__(self, checkpoint: str | Path, scenario, task: str) -> None:
        self.ctx, self.policy = load_sac(checkpoint, scenario, task)
        self.checkpoint = str(checkpoint)
        meta = self.policy.meta
        self.scaling = ActionScaling(tuple(meta["action_scale"]), tuple(meta["action_offset"]))
        self.actor_np = self.policy.actor.numpy_mean()
        self.q_np = (NumpyMLP(self.policy.critic.q1, "linear"), NumpyMLP(self.policy.critic.q2, "linear"))
        self.paths: list[CandidatePath] = []
        self.arrays = None
        p = self.ctx.vehicle
        self.lo, self.hi = np.array([-p.delta_max, p.a_min]), np.array([p.delta_max, p.a_max])
        self.reset()

    def reset(self) -> None:
        """A new drive: forget the path taken and the last command (a held stop angle starts straight)."""
        self.chosen = -1
        self.last_command = np.array([0.0, self.lo[1]])

    def set_candidates(self, paths: Sequence[CandidatePath]) -> None:
        self.paths = list(paths)
        self.arrays = stack_paths(self.paths) if self.paths else None
        self.chosen = -1

    def _q(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        x = np.concatenate([obs, action], -1)
        return np.minimum(self.q_np[0](x), self.q_np[1](x))

    def step(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> Decision:
        t0 = time.perf_counter()
        ego = np.asarray(ego, float)
        k = len(self.paths)
        if ego.shape != (6,) or not np.all(np.isfinite(ego)) or not k:
            u = np.array([float(np.clip(self.last_command[0], self.lo[0], self.hi[0])), self.lo[1]])
            return Decision(
                u,
                u.copy(),
                np.full(k, np.nan),
                self.chosen,
                "",
                False,
                "stop",
                np.zeros((2, 6)),
                u[None],
                time.perf_counter() - t0,
                "ego state invalid" if k else "no candidate paths",
            )
        vehicles = read_vehicles(vehicles, float(ego[4]), 2000.0, len(self.ctx.route_curvature))
        base = build_situation(self.ctx, ego, vehicles, lights, self.arrays, 0)
        seg = nearest_in_window(
            np.tile(ego[:2], (k, 1)),
            np.zeros(k, dtype=int),
            self.arrays,
            window=int(self.arrays.seg_len.shape[-1]),
            path_index=np.arange(k),
        )
        sit = Situation(
            np.tile(ego, (k, 1)),
            np.tile(base.others, (k, 1, 1)),
            np.tile(base.curvature, (k, 1)),
            np.arange(k),
            np.asarray(seg),
        )
        obs = encode(self.ctx, sit, self.arrays)
        actions = self.actor_np(obs)
        values = -self._q(obs, actions)
        switched = False
        if not 0 <= self.chosen < k:
            self.chosen = int(np.argmin(values))
        raw = self.scaling.to_physical(actions[self.chosen])
        cmd = np.clip(raw, self.lo, self.hi)
        if not np.all(np.isfinite(cmd)):
            cmd = np.array([0.0, self.lo[1]])
        self.last_command = cmd
        horizon = np.stack([ego, ego_step(ego, cmd, self.ctx.vehicle)])
        return Decision(
            cmd,
            raw,
            values,
            self.chosen,
            self.paths[self.chosen].id,
            switched,
            "disabled",
            horizon,
            cmd[None],
            time.perf_counter() - t0,
        )


# --------------------------------------------------------------------------------------------- training
def train_sac(
    scenario,
    task: str,
    out: Path,
    settings: SACSettings = SACSettings(),
    *,
    seed: int = 0,
    max_wall_s: float | None = None,
    progress: bool = True,
) -> dict:
    """Train SAC on ``task`` into ``out`` (see the module docstring); ``max_wall_s`` [s] bounds the run's
    time. Returns the summary."""
    from idc_planning.planner import pregenerated_paths

    from .env import SamplingEnv
    from .run_loop import RunLoop

    torch.set_num_threads(settings.threads)
    out.mkdir(parents=True, exist_ok=True)
    ctx = TaskContext(scenario, task, settings.encoder)
    env = SamplingEnv(ctx, pregenerated_paths(scenario, task), settings.env, seed=seed)
    try:
        # With a wall-time limit the step count at the end is unknown: the bar counts steps without an ETA.
        with RunLoop(
            out,
            until=settings.steps,
            max_wall_s=max_wall_s,
            checkpoint_every_s=settings.checkpoint_every_s,
            desc=f"SAC {task}",
            unit="step",
            show_total=max_wall_s is None,
            progress=progress,
        ) as loop:
            run = _SACRun(ctx, env, settings, seed, loop)
            loop.run(run.step, run.checkpoint)
            summary = {
                "task": task,
                "scenario": scenario.name,
                "algorithm": ALGORITHM,
                "seed": seed,
                "steps": loop.iteration,
                "updates": run.learner.updates,
                "episodes": run.episodes,
                "wall_time_s": loop.wall_s(),
                "outcomes": dict(sorted(run.outcomes.items())),
                "last": {**run.rates(), **run.losses},
                "reward": {"pass": settings.reward_pass, "fail": settings.reward_fail, "step_cost": settings.step_cost},
                "checkpoint": str(out / "model.pt"),
            }
            loop.write_summary(summary)
    finally:
        env.close()
    return summary


class _SACRun:
    """One SAC run's learner, replay buffer and episode bookkeeping, and the environment step and checkpoint
    :class:`~.run_loop.RunLoop` calls."""

    def __init__(self, ctx: TaskContext, env: SamplingEnv, settings: SACSettings, seed: int, loop: RunLoop) -> None:
        self.ctx, self.env, self.settings, self.seed, self.loop = ctx, env, settings, seed, loop
        self.learner = SACLearner(ctx.layout.dim, settings, seed)
        self.buffer = ReplayBuffer(settings.buffer_size, ctx.layout.dim)
        self.rng = np.random.default_rng(seed)
        self.metrics_log = loop.open_log("metrics.jsonl", append=False)
        self.episodes_log = loop.open_log("episodes.jsonl", append=False)
        self.recent: deque[str] = deque(maxlen=settings.recent_episodes)
        self.outcomes: dict[str, int] = {}
        self.episodes = 0
        self.ep_return = 0.0
        self.losses: dict[str, float] = {}
        env.reset()
        self.obs = encode(ctx, env.observe(), env.arrays)

    def rates(self) -> dict:
        """Success, collision and failure rates over the last ``recent_episodes`` episodes."""
        recent = self.recent
        n = max(len(recent), 1)
        return {
            "success_rate": sum(o == "passed" for o in recent) / n,
            "collision_rate": sum(o == "collision" for o in recent) / n,
            "failure_rate": sum(o in FAILURES for o in recent) / n,
            "recent_episodes": len(recent),
        }

    def checkpoint(self) -> None:
        save_sac(
            self.loop.out / "model.pt",
            self.learner,
            sac_meta(
                self.ctx,
                self.settings,
                steps=self.loop.iteration,
                episodes=self.episodes,
                seed=self.seed,
                wall_time_s=self.loop.wall_s(),
                **self.rates(),
            ),
        )

    def step(self, step: int) -> None:
        """Environment step ``step`` (uniform random actions for the first ``start_steps``), the episode's end
        when it ends, update rounds every ``update_every`` steps, metrics every ``log_every``."""
        s, env, loop = self.settings, self.env, self.loop
        a = self.rng.uniform(-1.0, 1.0, 2) if step <= s.start_steps else self.learner.act(self.obs)
        outcome = env.step(a)
        r = sparse_reward(outcome, s)
        next_obs = encode(self.ctx, env.observe(), env.arrays)
        self.buffer.add(self.obs, a, r, next_obs, outcome in TERMINAL)
        self.ep_return += r
        self.obs = next_obs
        if outcome is not None:
            self._end_episode(outcome, step)
        if step >= s.update_after and step % s.update_every == 0:
            for _ in range(s.updates_per_round):
                self.losses = self.learner.update(self.buffer.sample(s.batch_size, self.rng))
        if step % s.log_every == 0:
            m = {
                "step": step,
                "episodes": self.episodes,
                "updates": self.learner.updates,
                "wall_s": loop.wall_s(),
                **self.rates(),
                **self.losses,
            }
            self.metrics_log.write(m)
            loop.scalars("train", self.losses, step)
            loop.show(
                ep=self.episodes,
                succ=f"{m['success_rate']:.2f}",
                coll=f"{m['collision_rate']:.2f}",
                alpha=f"{self.learner.alpha:.3g}",
            )

    def _end_episode(self, outcome: str, step: int) -> None:
        env = self.env
        self.episodes += 1
        self.recent.append(outcome)
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
        self.episodes_log.write(
            {
                "episode": self.episodes,
                "step": step,
                "outcome": outcome,
                "return": self.ep_return,
                "length": env.steps,
                "path": env.path_index,
            }
        )
        self.loop.scalars("episode", {"return": self.ep_return, "length": env.steps}, step)
        self.loop.scalars("episode", {k: v for k, v in self.rates().items() if k != "recent_episodes"}, step)
        env.end_episode()
        env.reset()
        self.obs = encode(self.ctx, env.observe(), env.arrays)
        self.ep_return = 0.0


def make_settings(overrides: Mapping | None = None, source: str = "train-sac options") -> SACSettings:
    """:class:`SACSettings` with ``overrides`` (validated like a YAML file); a nested mapping (``env``,
    ``encoder``) overrides only the keys it names."""

    def merge(base: dict, new: Mapping) -> dict:
        for k, v in new.items():
            base[k] = merge(dict(base[k]), v) if isinstance(v, Mapping) and isinstance(base.get(k), dict) else v
        return base

    return from_mapping(SACSettings, merge(to_mapping(SACSettings()), overrides or {}), source=source)


__all__ = [
    "SACSettings",
    "sparse_reward",
    "SquashedGaussianActor",
    "TwinQ",
    "ReplayBuffer",
    "SACLearner",
    "SACController",
    "load_sac",
    "train_sac",
    "make_settings",
]
