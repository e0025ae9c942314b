"""Baseline controllers behind the tracker's interface (``set_candidates``, ``step`` -> Decision)."""

from __future__ import annotations

import time
from typing import Mapping, Sequence

import numpy as np

from idc_control.mpc import MPCController
from idc_control.situation import TaskContext, VehicleArrays
from idc_control.tracker import Decision
from idc_planning.path import Path


class MPCTracker:
    """The paper's Exp. 1 baseline: solve the OCP of every candidate with Ipopt, follow the cheapest."""

    def __init__(self, scenario, task: str) -> None:
        self.ctx = TaskContext(scenario, task)
        self.paths: list[Path] = []
        self.mpc: MPCController | None = None

    def reset(self) -> None:
        """A new drive: forget the warm starts."""
        if self.mpc is not None:
            self.mpc.reset()

    def set_candidates(self, paths: Sequence[Path]) -> None:
        if self.mpc is None or [p.id for p in paths] != [p.id for p in self.paths]:
            self.mpc = MPCController(self.ctx, list(paths))
        else:
            self.mpc.reset()
        self.paths = list(paths)

    def step(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> Decision:
        t0 = time.perf_counter()
        d = self.mpc.decide(np.asarray(ego, float), vehicles, lights)
        r = d.results[d.chosen]
        u = np.clip(
            d.u0,
            [-self.ctx.vehicle.delta_max, self.ctx.vehicle.a_min],
            [self.ctx.vehicle.delta_max, self.ctx.vehicle.a_max],
        )
        return Decision(
            u,
            d.u0.copy(),
            d.costs,
            d.chosen,
            self.paths[d.chosen].id,
            False,
            "disabled",
            r.x_seq,
            r.u_seq,
            time.perf_counter() - t0,
        )
