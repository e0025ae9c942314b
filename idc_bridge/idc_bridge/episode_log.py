"""The per-step record of a closed-loop episode (what the plots, the animation and the summaries read).

Filled by the training-side episode runner (no ROS) and by the ROS closed loop's recorder alike.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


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
        a = np.asarray(self.command)[:, 1] if self.command else np.zeros(1)
        ego = np.asarray(self.ego) if self.ego else np.zeros((1, 6))
        a_lat = ego[:, 2] * ego[:, 5]  # centripetal acceleration v * omega
        return {"task": self.task, "passed": passed, "outcome": self.outcome,
                "time_to_pass_s": self.steps * 0.1 if passed else None,
                "collisions": int(self.outcome == "collision"),
                "red_light_violations": int(self.outcome == "red_light"),
                "tracker_ms_p50": float(np.percentile(ms, 50)), "tracker_ms_p99": float(np.percentile(ms, 99)),
                "shield_rate": float(np.mean([s != "pass" for s in self.shield])) if self.shield else 0.0,
                "comfort_index": float(1.4 * np.sqrt(np.mean(a**2) + np.mean(a_lat**2))), "steps": self.steps,
                "queue_ahead": self.queue_ahead}

    def save(self, path: Path) -> None:
        d = asdict(self)
        d.pop("vehicles")
        path.write_text(json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
