"""Training configuration: typed, validated, with the ``paper`` and ``quick`` presets.

``paper`` is Table III exactly. ``quick`` (the field defaults) is for a 2-core CPU and about an hour per task:

* rho starts at 10 and is amplified by 1.5 every 1,000 iterations up to 300 (the paper's rho = 1 for the
  first 10,000 iterations leaves the policy colliding after an hour's worth of iterations: the probe saw
  33% collisions with it against 23% with rho = 10);
* horizon T = 30 (3 s): stopping from 8 m/s at -3 m/s^2 takes 2.7 s, so T = 25 cannot see the end of a stop;
* batch 512: half the cost per iteration of 1024 for little extra gradient noise at this learning rate;
* learning rates a third of Table III's (actor 1e-4, critic 3e-4, decayed linearly to 1e-5 over the run);
  gradients clipped to norm 10 (the authors');
* the position-free observation (``encoder.frame: ego``) with only leaders in the own route's slots, the own
  route's slots braking at 2.5 m/s^2 in the rollouts and a small lateral-acceleration cost: the recipe of the
  shipped left model (docs/models/left.md: 60 minutes, networks alone 3 collisions in 300 paired episodes);
* the actor's products in bfloat16 where the hardware has it (``actor_precision: auto``);
* the rollout is compiled in chunks of 5 steps (``compile_steps``): the first compile takes ~3 minutes, not the
  whole horizon's ~9, which an hour's run would not earn back. ``paper`` compiles all 25 steps as one graph;
* a snapshot every 2,000 iterations, to choose among a run's policies by closed-loop evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from idc_control.constraints import ConstraintSettings
from idc_control.situation import EncoderSettings
from idc_planning.settings import from_mapping, setting

Preset = Literal["quick", "paper"]


@dataclass(frozen=True)
class EnvSettings:
    """Sampling environment (SUMO) settings."""

    warm_up_s: float = setting(60.0, ge=0.0, doc="traffic warm-up before the first episode [s]")
    max_episode_steps: int = setting(600, ge=10, doc="episode length limit [steps of 0.1 s]: one signal cycle")
    start_before_stop_m: tuple[float, float] = setting((5.0, 35.0), doc="ego start distance before the stop line [m]")
    start_speed_mps: tuple[float, float] = setting((0.0, 8.0), doc="ego start speed range [m/s]")
    start_lateral_m: float = setting(0.5, ge=0.0, doc="max lateral start offset from the path [m]")
    start_heading_rad: float = setting(0.1, ge=0.0, doc="max start heading error [rad]")
    start_in_junction_fraction: float = setting(
        0.0,
        ge=0.0,
        le=1.0,
        doc="share of episodes that start on the path inside the junction (between stop and exit line) while "
        "the ego's light is green; the others start before the stop line. Training uses 0.25: a policy that "
        "still waits at the stop line otherwise never sees the states of finishing a turn. Evaluation: 0",
    )
    start_in_junction_lights: tuple[Literal["green", "yellow", "red"], ...] = setting(
        ("green",),
        doc="the ego's light states at which an episode may start inside the junction. Adding yellow and red "
        "gives the states of a permissive left turn that went at the end of its green and is clearing the "
        "junction while the crossing phase starts",
    )
    flow_scale: float = setting(1.0, gt=0.0, le=3.0, doc="multiplies the scenario's flows")
    exploration_noise: float = setting(0.1, ge=0.0, le=1.0, doc="Gaussian noise on normalized actions while sampling")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = setting("quick", doc="preset this configuration started from")
    iterations: int = setting(20000, ge=1, doc="optimizer iterations")
    batch_size: int = setting(512, ge=8, doc="states per iteration")
    horizon: int = setting(30, ge=1, le=200, doc="model rollout length T [steps of 0.1 s]")
    rho_init: float = setting(10.0, gt=0.0, doc="initial penalty factor")
    rho_amplifier: float = setting(1.5, ge=1.0, doc="penalty amplifier c")
    rho_interval: int = setting(1000, ge=1, doc="amplify rho every m iterations")
    rho_max: float = setting(300.0, gt=0.0, doc="upper bound on rho")
    actor_lr: tuple[float, float] = setting(
        (1e-4, 1e-5), doc="actor learning rate start, end (linear; Table III: 3e-4, 1e-5)"
    )
    critic_lr: tuple[float, float] = setting(
        (3e-4, 1e-5),
        doc="critic learning rate start, end (linear; Table III: 8e-4, 1e-5); a start of 0 freezes the "
        "critic, which keeps a continuation of a trained model from breaking (docs/TRAINING.md)",
    )
    grad_clip: float = setting(10.0, gt=0.0, doc="gradient norm clip")
    hidden: tuple[int, ...] = setting((256, 256), doc="hidden layer sizes")
    buffer_size: int = setting(500000, ge=1000, doc="replay buffer capacity [states]")
    env_steps_per_iteration: int = setting(4, ge=0, doc="environment steps sampled per iteration")
    initial_env_steps: int = setting(4000, ge=0, doc="states sampled before the first update")
    critic_includes_penalty: bool = setting(False, doc="critic target = cost + rho * penalty (paper: cost only)")
    cost_preset: Literal["authors", "paper"] = setting("authors", doc="stage-cost weights")
    lateral_accel_weight: float = setting(
        0.02,
        ge=0.0,
        doc="weight of (v_lon omega)^2 added to the preset's stage cost [s^4/m^2] (CostWeights.w_alat; "
        "the paper preset does not weight lateral acceleration)",
    )
    own_route_decel_mps2: float = setting(
        2.5,
        ge=0.0,
        le=10.0,
        doc="training rollouts brake the ego's own-route slots at this rate [m/s^2] down to standstill instead of "
        "F_pred's constant speed (0: the paper's model), so that the policy keeps the distance a braking leader "
        "needs",
    )
    priority_accel_mps2: float = setting(
        0.0,
        ge=0.0,
        le=10.0,
        doc="training rollouts speed up the moving vehicles of the routes the task yields to (the left turn's "
        "oncoming traffic) at this rate [m/s^2] up to the traffic's top speed instead of F_pred's constant "
        "speed (0: the paper's model), as the yield wall's gap test assumes",
    )
    eval_every: int = setting(2000, ge=1, doc="closed-loop evaluation every this many iterations")
    eval_episodes: int = setting(10, ge=0, doc="episodes per evaluation")
    checkpoint_every_s: float = setting(180.0, gt=0.0, doc="checkpoint period [s wall time]")
    snapshot_every: int = setting(
        2000,
        ge=0,
        doc="also keep DIR/snapshots/model_<iteration>.pt every this many iterations (0: off), to choose "
        "among a run's policies by closed-loop evaluation afterwards (docs/TRAINING.md)",
    )
    threads: int = setting(2, ge=1, doc="torch intra-op threads")
    compile: bool = setting(True, doc="torch.compile the rollout in chunks of compile_steps steps (the actor inside)")
    actor_precision: Literal["auto", "float32", "bfloat16"] = setting(
        "auto",
        doc="precision of the actor MLP's matrix products in the training rollout (torch.autocast; weights, "
        "optimizer state and the models stay float32). auto: bfloat16 on a CUDA device with bf16 and on a "
        "CPU with AVX512_BF16 or AMX (elsewhere bf16 is emulated, slower than float32), else float32 "
        "(gep.resolve_actor_precision; the run's summary and checkpoints record which; timings in "
        "docs/BENCHMARKS.md)",
    )
    compile_steps: int = setting(
        5,
        ge=1,
        le=200,
        doc="rollout steps per compiled graph: longer fuses more and compiles longer (timings in docs/BENCHMARKS.md)",
    )
    frozen_inputs: tuple[str, ...] = setting(
        (),
        doc="observation entries whose input weights (actor and critic) are not trained: layout names "
        "('lu0.x'), slots ('lu0') or interested routes ('lu'). For continuing a model on new states "
        "without also learning inputs it had at zero weight",
    )
    env: EnvSettings = setting(EnvSettings(start_in_junction_fraction=0.25))
    encoder: EncoderSettings = setting(EncoderSettings(frame="ego", own_route_leaders_only=True))
    constraints: ConstraintSettings = setting(ConstraintSettings())


PRESETS = {
    "quick": TrainConfig(),
    "paper": TrainConfig(
        preset="paper",
        iterations=200000,
        batch_size=1024,
        horizon=25,
        rho_init=1.0,
        rho_amplifier=1.1,
        rho_interval=10000,
        rho_max=1e9,
        env_steps_per_iteration=10,
        actor_lr=(3e-4, 1e-5),
        critic_lr=(8e-4, 1e-5),
        lateral_accel_weight=0.0,
        own_route_decel_mps2=0.0,
        compile_steps=25,
        snapshot_every=0,
        actor_precision="float32",
        encoder=EncoderSettings(),
    ),
}


def make_config(preset: Preset, overrides: dict | None = None) -> TrainConfig:
    """The preset with ``overrides`` (validated like a YAML file). A nested mapping (``env``, ``encoder``,
    ``constraints``) overrides only the keys it names; the preset's others stay."""
    from idc_planning.settings import to_mapping

    def merged(base: dict, over: dict) -> dict:
        out = dict(base)
        for k, v in over.items():
            out[k] = merged(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
        return out

    return from_mapping(TrainConfig, merged(to_mapping(PRESETS[preset]), overrides or {}), source=f"preset {preset}")


__all__ = ["EnvSettings", "TrainConfig", "PRESETS", "make_config", "replace"]
