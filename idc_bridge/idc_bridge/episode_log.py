"""The per-step record of a closed-loop episode (what the plots, the animation and the summaries read).

Filled by the training-side episode runner (no ROS) and by the ROS closed loop's recorder alike.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from idc_control.vehicle import VehicleParams, ego_step


def body_accelerations(ego, command, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and lateral acceleration of the car body at each logged step [m/s^2], from the logged
    states ``ego`` (N x 6: [p_x, p_y, v_lon, v_lat, phi, omega]) and commands ``command`` (N x 2: [delta, a])
    at the control period ``dt`` [s].

    a_x = dv_lon/dt - v_lat * omega over the step to the next logged state (the last step: its command, the
    speed kept >= 0 as F_ego keeps it), i.e. the commanded acceleration as far as the car follows it: a brake
    held at standstill does not accelerate anybody (0 m/s^2, not the -3 commanded). a_y = v_lon * omega.
    """
    ego = np.asarray(ego, dtype=float).reshape(-1, 6)
    u = np.asarray(command, dtype=float).reshape(-1, 2)
    a = u[:, 1]
    if len(ego) != len(a):
        raise ValueError(f"body_accelerations: {len(ego)} states but {len(a)} commands")
    if not len(ego):
        return np.zeros(0), np.zeros(0)
    v, vy, w = ego[:, 2], ego[:, 3], ego[:, 5]
    # F_ego's speed update does not involve the vehicle parameters, so the defaults serve any car.
    v_last = float(ego_step(ego[-1], u[-1], VehicleParams(), dt)[2])
    return (np.append(v[1:], v_last) - v) / dt - vy * w, v * w


def comfort_index(a_x, a_y) -> float:
    """The paper's comfort index 1.4 sqrt(mean(a_x^2) + mean(a_y^2)) over all steps (docs/ARCHITECTURE.md), from the
    body's longitudinal and lateral accelerations [m/s^2] (:func:`body_accelerations`); 0 for no steps."""
    a_x, a_y = np.asarray(a_x, dtype=float), np.asarray(a_y, dtype=float)
    if not a_x.size:
        return 0.0
    return float(1.4 * np.sqrt(np.mean(a_x**2) + np.mean(a_y**2)))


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
    queue_ahead: int | None = None  # vehicles of the ego's route ahead of it at the start (situation.queue_ahead)

    def summary(self) -> dict:
        ms = np.asarray(self.compute_ms) if self.compute_ms else np.zeros(1)
        passed = self.outcome == "passed"
        a_x, a_y = body_accelerations(self.ego, self.command)
        return {
            "task": self.task,
            "passed": passed,
            "outcome": self.outcome,
            "time_to_pass_s": self.steps * 0.1 if passed else None,
            "collisions": int(self.outcome == "collision"),
            "red_light_violations": int(self.outcome == "red_light"),
            "tracker_ms_p50": float(np.percentile(ms, 50)),
            "tracker_ms_p99": float(np.percentile(ms, 99)),
            "shield_rate": float(np.mean([s != "pass" for s in self.shield])) if self.shield else 0.0,
            "comfort_index": comfort_index(a_x, a_y),
            "steps": self.steps,
            "queue_ahead": self.queue_ahead,
        }

    def save(self, path: Path) -> None:
        d = asdict(self)
        d.pop("vehicles")
        path.write_text(json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
