"""The system model f of the OCP: ego dynamics, prediction of the others, path tracking errors, cost and
constraint penalties on a (batched) :class:`Situation`. Training rolls it forward in torch; the shield and
the MPC baseline use the same pieces in numpy/casadi.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from idc_planning.path import PathArrays, advance_segment

from .constraints import ConstraintSettings, RoadBounds, penalty
from .cost import CostWeights, stage_cost
from .prediction import predict_step, slow_down, speed_up
from .situation import Situation, TaskContext
from .encoder import _as_tensor, ref_errors
from .vehicle import ActionScaling, VehicleParams, ego_step


@dataclass(frozen=True)
class StepTerms:
    cost: Any  # (B,) stage cost l
    veh_penalty: Any  # (B,)
    road_penalty: Any  # (B,)


class SystemModel:
    """f(s, u) and the stage terms for one task; ``arrays`` may be numpy or torch (same device as states)."""

    def __init__(
        self,
        ctx: TaskContext,
        arrays: PathArrays,
        *,
        weights: CostWeights = CostWeights(),
        constraints: ConstraintSettings = ConstraintSettings(),
        dt: float = 0.1,
        own_route_decel_mps2: float = 0.0,
        priority_accel_mps2: float = 0.0,
    ) -> None:
        self.ctx = ctx
        self.arrays = arrays
        self.weights = weights
        self.constraints = constraints
        self.road = RoadBounds.for_task(ctx.scenario, ctx.task)
        self.vehicle: VehicleParams = ctx.vehicle
        self.scaling = ActionScaling.from_vehicle(ctx.vehicle)
        self.dt = dt
        # F_pred's speeds are constant (the paper); > 0 brakes the slots of the ego's own route instead
        decel = np.zeros(ctx.layout.n_slots)
        if ctx.own_route_slots is not None:
            decel[ctx.own_route_slots] = own_route_decel_mps2
        self._braking = bool(decel.any())
        self.own_route_decel = decel if isinstance(arrays.xy, np.ndarray) else _as_tensor(decel, arrays.xy)
        # > 0 speeds up the moving vehicles of the routes the task yields to (up to the traffic's top speed)
        accel = np.array([priority_accel_mps2 if r in ctx.spec.yield_to else 0.0 for r in ctx.slots.route])
        self._speeding = bool(accel.any())
        self.priority_accel = accel if isinstance(arrays.xy, np.ndarray) else _as_tensor(accel, arrays.xy)
        self.traffic_max_speed = float(ctx.scenario.spec.traffic.vehicle.max_speed_mps)

    def ref(self, sit: Situation) -> tuple:
        """Path errors (delta_p, delta_phi, delta_v, query) of ``sit``: pass them to encode and terms."""
        return ref_errors(sit.ego, self.arrays, sit.path_index, sit.segment)

    def terms(self, sit: Situation, u: Any, ref: tuple | None = None) -> StepTerms:
        """Stage cost and penalties of applying physical control ``u`` (B, 2) in ``sit``."""
        dp, dphi, dv, _ = ref if ref is not None else self.ref(sit)
        veh, road = penalty(sit.ego, sit.others, self.road, self.constraints)
        return StepTerms(stage_cost(sit.ego, u, dp, dphi, dv, self.weights), veh, road)

    def step(self, sit: Situation, u: Any) -> Situation:
        """The next situation after physical control ``u`` (B, 2)."""
        ego = ego_step(sit.ego, u, self.vehicle, self.dt)
        others = predict_step(sit.others, sit.curvature, self.ctx.scenario, self.dt)
        if self._braking:
            others = slow_down(others, self.own_route_decel, self.dt)
        if self._speeding:
            others = speed_up(others, self.priority_accel, self.traffic_max_speed, self.dt)
        seg = advance_segment(ego[..., :2], sit.segment, self.arrays, sit.path_index)
        return Situation(ego, others, sit.curvature, sit.path_index, seg)
