"""Safety constraints and their penalty (seed paper eq. 1 and 11): vehicles, road edges, red light.

Every vehicle is two circles on its heading axis. The vehicle constraint keeps every ego circle at least
``veh_safe_distance_m`` (centre to centre) from every circle of every slot; the red light acts through the
virtual stopped vehicles in the slots; a speed limit (``speed_limit_mps``) counts with the road. The road
constraint keeps both ego circles at least
``road_margin_m`` inside the edges of the entry carriageway (upstream of the stop line) and of the exit
carriageway (past the exit line); on the approach the "road" is the ego's entry lane (see
:class:`RoadBounds`). The penalty is the sum of squared violations.

Defaults and why: circles at +-1.4 m on a 4.8 x 2.0 m car cover its body with radius ~1.7 m. The
authors trained with a 3.5 m centre distance and checked 2.5 m as the real limit; 3.5 m keeps a margin
for prediction error and is the default for training (``veh_safe_distance_m``), 2.5 m for
``collision_distance_m``. The road margin of 1.0 m keeps the circle centres a half car width inside (on a 3.75 m entry
lane that leaves +-0.875 m around the lane centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from idc_planning.path import array_module
from idc_planning.scenario import Scenario
from idc_planning.settings import setting


@dataclass(frozen=True)
class ConstraintSettings:
    circle_offset_m: float = setting(1.4, ge=0.0, doc="circle centres at +- this along the heading [m]")
    veh_safe_distance_m: float = setting(3.5, gt=0.0, doc="required circle centre distance [m]")
    collision_distance_m: float = setting(2.5, gt=0.0, doc="centre distance counted as a collision [m]")
    road_margin_m: float = setting(1.0, ge=0.0, doc="circle centre distance kept from road edges [m]")
    eps: float = setting(1e-4, gt=0.0, doc="sqrt(d^2 + eps) keeps gradients finite at d = 0 [m^2]")
    speed_limit_mps: float = setting(
        9.0,
        gt=0.0,
        doc="ego speeds above this are a rule violation, penalized with the road edges [m/s]; "
        "without it the left-turn policy learned to rush the junction at 11 m/s (path 8 m/s) "
        "to clear it before the constant-speed predictions of oncoming traffic arrive",
    )


@dataclass(frozen=True)
class RoadBounds:
    """Where the ego may drive on the approach and on the exit of a task.

    Each arm is given by its outward direction, its stop (or exit) line distance from the centre and the
    allowed range of the lateral coordinate ``lat`` measured from the median (inbound lanes: to the right
    of the inbound direction; outbound lanes: to the right of the outbound direction). On the approach the
    ego keeps to its entry lane (no lane change into the queue beside it); on the exit the whole outbound
    carriageway is open, since the candidates end in different lanes.
    """

    entry_dir: tuple[float, float]
    entry_stop: float
    entry_range: tuple[float, float]
    exit_dir: tuple[float, float]
    exit_stop: float
    exit_range: tuple[float, float]

    @classmethod
    def for_task(cls, scenario: Scenario, task: str) -> "RoadBounds":
        route = scenario.task_route(task)
        a, b = scenario.arms[route.from_arm], scenario.arms[route.to_arm]
        lane = scenario.lanes[scenario.task(task).entry_lane]
        da = (math.cos(math.radians(a.direction_deg)), math.sin(math.radians(a.direction_deg)))
        db = (math.cos(math.radians(b.direction_deg)), math.sin(math.radians(b.direction_deg)))
        half = 0.5 * lane.width_m
        return cls(
            da,
            a.stop_line_m,
            (lane.offset_m - half, lane.offset_m + half),
            db,
            b.stop_line_m,
            (0.0, sum(ln.width_m for ln in b.lanes_out)),
        )

    def arms(self):
        """(outward direction, line distance, lateral range, sign of the lateral axis) of entry and exit."""
        return (
            (self.entry_dir, self.entry_stop, self.entry_range, 1.0),
            (self.exit_dir, self.exit_stop, self.exit_range, -1.0),
        )


def circles(xy: Any, phi: Any, offset: float):
    """Front and rear circle centres (..., 2, 2) of vehicles at ``xy`` (..., 2) with heading ``phi``."""
    xp = array_module(xy)
    d = xp.stack([xp.cos(phi), xp.sin(phi)], -1) * offset
    return xp.stack([xy + d, xy - d], -2)


def vehicle_distances(ego: Any, others: Any, s: ConstraintSettings) -> Any:
    """Centre distances (..., M, 4) between the 2 ego circles and the 2 circles of each of M slots."""
    xp = array_module(ego)
    ce = circles(ego[..., :2], ego[..., 4], s.circle_offset_m)  # (..., 2, 2)
    co = circles(others[..., :2], others[..., 3], s.circle_offset_m)  # (..., M, 2, 2)
    diff = ce[..., None, :, None, :] - co[..., :, None, :, :]  # (..., M, 2, 2, 2)
    d2 = (diff**2).sum(-1)
    return xp.sqrt(d2 + s.eps).reshape(*d2.shape[:-2], 4)


def road_violation(ego: Any, road: RoadBounds, s: ConstraintSettings) -> Any:
    """Per ego circle (..., 2): how far [m] it is inside the margin to an edge (0 = no violation)."""
    xp = array_module(ego)
    c = circles(ego[..., :2], ego[..., 4], s.circle_offset_m)  # (..., 2, 2)
    out = []
    for d, stop, (lo, hi), sign in road.arms():
        along = c[..., 0] * d[0] + c[..., 1] * d[1]
        # lateral coordinate from the median: inbound lanes to the right of the inbound direction (-d).
        lateral = sign * (c[..., 0] * (-d[1]) + c[..., 1] * d[0])
        low = xp.clip(lo + s.road_margin_m - lateral, 0.0, None)
        high = xp.clip(lateral - (hi - s.road_margin_m), 0.0, None)
        on_arm = along > stop
        out.append(xp.where(on_arm, low + high, low * 0.0))
    return out[0] + out[1]


def penalty(ego: Any, others: Any, road: RoadBounds, s: ConstraintSettings):
    """Squared-violation penalties (vehicle, road and speed limit), each (...,); numpy or torch."""
    xp = array_module(ego)
    dist = vehicle_distances(ego, others, s)
    veh = (xp.clip(s.veh_safe_distance_m - dist, 0.0, None) ** 2).sum((-1, -2))
    rv = road_violation(ego, road, s)
    over = xp.clip(ego[..., 2] - s.speed_limit_mps, 0.0, None)
    return veh, (rv**2).sum(-1) + over**2


def collided(ego: np.ndarray, others: np.ndarray, s: ConstraintSettings) -> Any:
    """Whether any circle pair is closer than ``collision_distance_m`` (...,)."""
    return (vehicle_distances(ego, others, s) < s.collision_distance_m).any(-1).any(-1)


def overlapping(
    ego: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    distance_m: float,
    s: ConstraintSettings = ConstraintSettings(),
) -> np.ndarray:
    """Indices of vehicles (centre x, y [m], heading [rad]) with a circle closer than ``distance_m`` to one of
    the ego's: where the ego cannot be placed (start states, re-insertion into traffic)."""
    if not len(x):
        return np.zeros(0, dtype=int)
    others = np.stack([x, y, np.zeros_like(x), heading], -1)
    return np.flatnonzero((vehicle_distances(ego, others, s) < distance_m).any(-1))


@nb.njit(cache=True)
def first_overlap(ego, x, y, heading, offset, distance):
    """Index of the first vehicle whose circles (two per vehicle, ``offset`` [m] fore and aft of the centre on
    its heading, as the constraints place them) come closer than ``distance`` [m] to the ego's; -1 if none."""
    ce, se = math.cos(ego[4]), math.sin(ego[4])
    for m in range(x.shape[0]):
        co, so = math.cos(heading[m]), math.sin(heading[m])
        for i in (-1.0, 1.0):
            ex, ey = ego[0] + i * offset * ce, ego[1] + i * offset * se
            for j in (-1.0, 1.0):
                dx, dy = x[m] + j * offset * co - ex, y[m] + j * offset * so - ey
                if dx * dx + dy * dy < distance * distance:
                    return m
    return -1


# Compiled (numba) twins for the shield, one ego state at a time (tested against the functions above).


@nb.njit(cache=True)
def pair_distances(x, others, offset, out):
    """Circle centre distances (M, 2 ego, 2 other) into ``out`` between one ego state ``x`` and slots (M, 4)."""
    ce, se = math.cos(x[4]) * offset, math.sin(x[4]) * offset
    for m in range(others.shape[0]):
        co, so = math.cos(others[m, 3]) * offset, math.sin(others[m, 3]) * offset
        for i in range(2):
            sx = 1.0 - 2.0 * i
            ex, ey = x[0] + sx * ce, x[1] + sx * se
            for j in range(2):
                sy = 1.0 - 2.0 * j
                dx, dy = ex - (others[m, 0] + sy * co), ey - (others[m, 1] + sy * so)
                out[m, i, j] = math.sqrt(dx * dx + dy * dy)


@nb.njit(cache=True)
def road_excess(x, offset, dirs, stops, ranges, signs, margin):
    """How far [m] a circle centre of the ego state ``x`` lies outside the road band (``margin`` inside the
    edges, as the shield checks it); 0 if none does."""
    excess = 0.0
    c, s = math.cos(x[4]) * offset, math.sin(x[4]) * offset
    for i in range(2):
        sx = 1.0 - 2.0 * i
        cx, cy = x[0] + sx * c, x[1] + sx * s
        for a in range(dirs.shape[0]):
            along = cx * dirs[a, 0] + cy * dirs[a, 1]
            lat = signs[a] * (cy * dirs[a, 0] - cx * dirs[a, 1])
            if along > stops[a]:
                excess = max(excess, ranges[a, 0] + margin - lat, lat - ranges[a, 1] + margin)
    return excess
