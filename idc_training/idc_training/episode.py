"""A closed-loop episode of the tracker in SUMO traffic (no ROS): the demo and the evaluation's core.

The tracker (critic selection, actor, QP shield) decides on the same raw inputs the node gets (ego state,
all vehicles, light states); the ego model integrates the command; SUMO moves the traffic around the ego.
Everything needed for plots and the paper's Fig. 6 is logged per step.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from idc_control.tracker import Tracker

from .env import CODE_LIGHT, SamplingEnv


@dataclass
class EpisodeLog:
    task: str
    outcome: str
    steps: int
    t: list = field(default_factory=list)  # [s]
    ego: list = field(default_factory=list)  # [p_x, p_y, v_lon, v_lat, phi, omega]
    command: list = field(default_factory=list)  # [delta, a]
    raw_action: list = field(default_factory=list)
    chosen: list = field(default_factory=list)
    values: list = field(default_factory=list)
    shield: list = field(default_factory=list)
    compute_ms: list = field(default_factory=list)
    light: list = field(default_factory=list)  # the ego's signal group state
    vehicles: list = field(default_factory=list)  # per step: (x, y, heading) arrays, for the animation

    def summary(self) -> dict:
        ms = np.asarray(self.compute_ms) if self.compute_ms else np.zeros(1)
        passed = self.outcome == "passed"
        a = np.asarray(self.command)[:, 1] if self.command else np.zeros(1)
        ego = np.asarray(self.ego) if self.ego else np.zeros((1, 6))
        a_lat = ego[:, 2] * ego[:, 5]  # centripetal acceleration v * omega
        return {"task": self.task, "passed": passed, "outcome": self.outcome,
                "time_to_pass_s": self.steps * 0.1 if passed else None,
                "collisions": int(self.outcome == "collision"),
                "red_light_violations": int(self.outcome == "red_light"),
                "tracker_ms_p50": float(np.percentile(ms, 50)), "tracker_ms_p99": float(np.percentile(ms, 99)),
                "shield_rate": float(np.mean([s != "pass" for s in self.shield])) if self.shield else 0.0,
                "comfort_index": float(1.4 * np.sqrt(np.mean(a**2) + np.mean(a_lat**2))), "steps": self.steps}

    def save(self, path: Path) -> None:
        d = asdict(self)
        d.pop("vehicles")
        path.write_text(json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def run_episode(env: SamplingEnv, tracker: Tracker, record_vehicles: bool = False) -> EpisodeLog:
    """Drive one episode from a fresh start with the tracker; returns the log."""
    env.reset()
    tracker.set_candidates(env.paths)
    log = EpisodeLog(env.ctx.task, "timeout", 0)
    while True:
        veh = env.sim.vehicles()
        lights = {g: CODE_LIGHT[int(c)] for g, (c, _) in env.sim.traffic_lights().items()}
        d = tracker.step(env.ego, veh, lights)
        log.t.append(env.steps * 0.1)
        log.ego.append(env.ego.tolist())
        log.command.append(d.command.tolist())
        log.raw_action.append(d.raw_action.tolist())
        log.chosen.append(d.chosen)
        log.values.append(np.asarray(d.values).tolist())
        log.shield.append(d.shield_status)
        log.compute_ms.append(d.compute_s * 1e3)
        log.light.append(lights.get(env.ctx.signal_group, "red"))
        if record_vehicles:
            log.vehicles.append(np.stack([veh.x, veh.y, veh.heading], -1) if len(veh) else np.zeros((0, 3)))
        outcome = env.step(env.scaling.to_normalized(d.command))
        if outcome is not None:
            log.outcome, log.steps = outcome, env.steps
            env.end_episode()
            return log
