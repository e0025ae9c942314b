"""How an episode ends: collision, leaving the road, entering on red, or passing the junction.

One judge for the training environment, the evaluation and the bridge's co-simulation.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Mapping

import numpy as np

from .constraints import ConstraintSettings, RoadBounds, collided, road_violation
from .situation import TaskContext, VehicleArrays
from .right_of_way import red_wall_active

OUTCOMES = ("passed", "collision", "off_road", "red_light", "timeout")


class EpisodeJudge:
    """Checks one step of an episode. ``collision`` uses the constraint set's collision distance (2.5 m
    between circle centres), ``off_road`` a circle centre beyond the allowed band, ``red_light`` an ego
    that crossed its stop line while its light was red, ``passed`` the ego 10 m beyond the exit line."""

    def __init__(
        self, ctx: TaskContext, constraints: ConstraintSettings = ConstraintSettings(), passed_after_m: float = 10.0
    ) -> None:
        self.ctx, self.collision = ctx, constraints
        self.off_road = replace(constraints, road_margin_m=0.0)
        self.road = RoadBounds.for_task(ctx.scenario, ctx.task)
        exit_lane = ctx.scenario.lanes[ctx.spec.exit_lanes[0]]
        self.exit_dir = exit_lane.direction
        self.exit_stop = ctx.scenario.arms[exit_lane.arm].stop_line_m
        self.passed_after_m = passed_after_m

    def red_wall(self, ego: np.ndarray, lights: Mapping[str, str]) -> bool:
        """Whether the ego is before its stop line while its light is red (call before the step)."""
        return lights.get(self.ctx.signal_group) == "red" and red_wall_active(self.ctx, ego, "red")

    def judge(self, ego: np.ndarray, vehicles: VehicleArrays, red_before: bool) -> str | None:
        """The outcome after a step to ``ego``, or None while the episode goes on."""
        if len(vehicles.x):
            others = np.stack([vehicles.x, vehicles.y, vehicles.speed, vehicles.heading], -1)
            if collided(ego, others, self.collision):
                return "collision"
        if (road_violation(ego, self.road, self.off_road) > 0).any():
            return "off_road"
        if red_before and not red_wall_active(self.ctx, ego, "red"):
            return "red_light"
        if float(np.dot(ego[:2], self.exit_dir)) - self.exit_stop > self.passed_after_m:
            return "passed"
        return None


def collision_report(
    ego: np.ndarray, vehicles: VehicleArrays, ctx: TaskContext, constraints: ConstraintSettings = ConstraintSettings()
) -> dict | None:
    """Who hit whom, for a collision outcome: the vehicle nearest to the ego (by circle distance) seen from
    the ego. ``side`` is ``front`` / ``rear`` (the other within a car width of the ego's axis, ahead or
    behind: the ego drove into it, or it into the ego) or ``left`` / ``right``. None without vehicles."""
    if not len(vehicles.x):
        return None
    from .constraints import vehicle_distances

    others = np.stack([vehicles.x, vehicles.y, vehicles.speed, vehicles.heading], -1)
    k = int(np.argmin(vehicle_distances(ego, others, constraints).min(-1)))
    c, s = math.cos(ego[4]), math.sin(ego[4])
    dx, dy = vehicles.x[k] - ego[0], vehicles.y[k] - ego[1]
    lon, lat = c * dx + s * dy, -s * dx + c * dy
    width = ctx.vehicle.width
    side = ("front" if lon > 0 else "rear") if abs(lat) < width else ("left" if lat > 0 else "right")
    codes = {r.index: code for code, r in ctx.scenario.routes.items()}
    return {
        "other": vehicles.ids[k] if len(vehicles.ids) > k else str(k),
        "other_route": codes.get(int(vehicles.route[k]), "?"),
        "side": side,
        "rel_lon_m": float(lon),
        "rel_lat_m": float(lat),
        "rel_heading_rad": float(math.remainder(float(vehicles.heading[k]) - float(ego[4]), 2 * math.pi)),
        "ego_speed_mps": float(ego[2]),
        "other_speed_mps": float(vehicles.speed[k]),
        "ego_in_junction": bool(ctx.scenario.in_junction(np.asarray(ego[:2]))),
    }


def _hit_within(
    ego: np.ndarray,
    u: np.ndarray,
    others: np.ndarray,
    ctx: TaskContext,
    constraints: ConstraintSettings,
    steps: int,
    decel: np.ndarray,
    reaction_steps: int,
) -> np.ndarray:
    """Mask (n,) of the vehicles (R, n, 4) that come within the collision distance of the ego over ``steps``
    steps of 0.1 s, the ego under the constant command ``u`` (2,), the vehicles moved with F_pred (no turn),
    each of the R predictions braking at its ``decel`` (R,) [m/s^2] (0: constant speed) from step
    ``reaction_steps`` on; a vehicle counts if any of its predictions hits."""
    from .constraints import vehicle_distances
    from .prediction import predict_step
    from .vehicle import ego_step

    dt = 0.1
    o, x = others.copy(), np.asarray(ego, float).copy()
    hit = np.zeros(others.shape[1], dtype=bool)
    for k in range(steps):
        x = ego_step(x, u, ctx.vehicle, dt)
        o = predict_step(o, np.zeros(o.shape[:-1]), ctx.scenario, dt)
        if k >= reaction_steps:
            o[..., 2] = np.maximum(o[..., 2] - decel[:, None] * dt, 0.0)
        for row in o:
            hit |= (vehicle_distances(x, row, constraints) < constraints.collision_distance_m).any(-1)
    return hit


def _ego_frame(ego: np.ndarray, vehicles: VehicleArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicle slots (N, 4) = [x, y, v, phi] and their longitudinal and lateral offsets (N,) in the ego frame."""
    others = np.stack([vehicles.x, vehicles.y, vehicles.speed, vehicles.heading], -1)
    c, s = math.cos(ego[4]), math.sin(ego[4])
    dx, dy = others[:, 0] - ego[0], others[:, 1] - ego[1]
    return others, c * dx + s * dy, -s * dx + c * dy


def unavoidable_ahead(
    ego: np.ndarray,
    vehicles: VehicleArrays,
    ctx: TaskContext,
    constraints: ConstraintSettings = ConstraintSettings(),
    steps: int = 30,
    look_ahead_m: float = 40.0,
    leader_decel_mps2: float | None = None,
) -> np.ndarray:
    """Indices of vehicles ahead of the ego that it would hit even braking fully from now on: a start state
    with any of them is doomed. The others move with F_pred twice, keeping their speed and braking at
    ``leader_decel_mps2`` [m/s^2] (default: the scenario traffic's ``decel_mps2``; 0 = constant speed only):
    a leader may brake the moment the ego appears behind it, and SUMO's drivers do."""
    if not len(vehicles.x):
        return np.zeros(0, dtype=int)
    others, lon, lat = _ego_frame(ego, vehicles)
    cand = np.flatnonzero((lon > 0) & (np.hypot(lon, lat) < look_ahead_m))
    if not len(cand):
        return cand
    decel = ctx.scenario.spec.traffic.vehicle.decel_mps2 if leader_decel_mps2 is None else leader_decel_mps2
    hit = _hit_within(
        ego,
        np.array([0.0, ctx.vehicle.a_min]),
        np.stack([others[cand]] * 2),
        ctx,
        constraints,
        steps,
        np.array([0.0, decel]),
        0,
    )
    return cand[hit]


def unavoidable_behind(
    ego: np.ndarray,
    vehicles: VehicleArrays,
    ctx: TaskContext,
    constraints: ConstraintSettings = ConstraintSettings(),
    steps: int = 30,
    look_back_m: float = 30.0,
    lateral_m: float = 2.0,
    decel_mps2: float | None = None,
    reaction_steps: int = 1,
) -> np.ndarray:
    """Indices of the vehicles behind the ego in its lane (within ``lateral_m`` of its axis, heading within
    45 deg) that would drive into it although they brake at ``decel_mps2`` [m/s^2] (default: the scenario
    traffic's decel) after ``reaction_steps`` steps of 0.1 s, the ego keeping its speed: a start state with one
    of them (a slow ego placed just ahead of a faster car) is doomed from behind."""
    if not len(vehicles.x):
        return np.zeros(0, dtype=int)
    others, lon, lat = _ego_frame(ego, vehicles)
    aligned = np.cos(others[:, 3] - ego[4]) > math.cos(math.pi / 4)
    cand = np.flatnonzero((lon < 0) & (lon > -look_back_m) & (np.abs(lat) < lateral_m) & aligned)
    if not len(cand):
        return cand
    decel = ctx.scenario.spec.traffic.vehicle.decel_mps2 if decel_mps2 is None else decel_mps2
    hit = _hit_within(ego, np.zeros(2), others[cand][None], ctx, constraints, steps, np.array([decel]), reaction_steps)
    return cand[hit]
