"""A closed-loop episode of the tracker in SUMO traffic (no ROS): the demo and the evaluation's core.

The tracker (critic selection, actor, QP shield) decides on the same raw inputs the node gets (ego state,
all vehicles, light states); the ego model integrates the command; SUMO moves the traffic around the ego.
Everything needed for plots and the paper's Fig. 6 is logged per step.
"""

from __future__ import annotations

import numpy as np

from idc_bridge.episode_log import EpisodeLog
from idc_control.situation import queue_ahead
from idc_control.tracker import Decision, Tracker

from .env import SamplingEnv


def record_decision(log: EpisodeLog, t: float, ego: np.ndarray, d: Decision, light: str) -> None:
    """Append one control cycle to ``log``: time [s], ego state, the tracker's decision, the ego's light."""
    log.t.append(t)
    log.ego.append(np.asarray(ego).tolist())
    log.command.append(d.command.tolist())
    log.raw_action.append(d.raw_action.tolist())
    log.chosen.append(d.chosen)
    log.values.append(np.asarray(d.values).tolist())
    log.shield.append(d.shield_status)
    log.compute_ms.append(d.compute_s * 1e3)
    log.light.append(light)


def run_episode(env: SamplingEnv, tracker: Tracker, record_vehicles: bool = False) -> EpisodeLog:
    """Drive one episode from a fresh start with the tracker, reset first (the episode does not depend on the one
    before it); returns the log."""
    env.reset()
    tracker.reset()
    tracker.set_candidates(env.paths)
    log = EpisodeLog(env.ctx.task, "timeout", 0)
    while True:
        veh = env.sim.vehicles()
        lights = env.sim.light_states()
        if log.queue_ahead is None:
            log.queue_ahead = queue_ahead(env.ctx, env.ego, veh)
        d = tracker.step(env.ego, veh, lights)
        record_decision(log, env.steps * 0.1, env.ego, d, lights.get(env.ctx.signal_group, "red"))
        if record_vehicles:
            log.vehicles.append(np.stack([veh.x, veh.y, veh.heading], -1) if len(veh) else np.zeros((0, 3)))
        outcome = env.step(env.scaling.to_normalized(d.command))
        if outcome is not None:
            log.outcome, log.steps = outcome, env.steps
            env.end_episode()
            return log
