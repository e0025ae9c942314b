"""Static path planning (seed paper Algorithm 1): cubic Bezier candidate paths from the road topology.

One candidate per exit lane of the task, all from the task's entry lane: a straight lead-in along the
entry lane, a cubic Bezier through the junction from the entry stop line to the exit lane, and a straight
lead-out along the exit lane. Two modes, as in the paper:

* ``pregenerated``: the paths depend on the map only and are computed once.
* ``realtime``: the Bezier starts at the ego pose and is replanned as the ego moves.

Points are equally spaced in arc length; the heading is the Bezier's analytic tangent (the paper takes
finite differences of the points, which this equals to O(spacing^2) but without the lag of a one-sided
difference). Expected speed per point comes from :class:`SpeedProfile`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .path import Path
from .scenario import Scenario
from .settings import setting

Mode = Literal["pregenerated", "realtime"]


MAX_SPEED_LIMIT_MPS = 100.0  # a straight (curvature ~0) is limited to this: finite, far above any vehicle's


def curve_speed_limit(curvature: np.ndarray, lateral_accel_mps2: float) -> np.ndarray:
    """The speed (N,) [m/s] at which ``curvature`` (N,) [1/m] asks for ``lateral_accel_mps2``: sqrt(a / |k|),
    at most :data:`MAX_SPEED_LIMIT_MPS`."""
    return np.minimum(np.sqrt(lateral_accel_mps2 / np.maximum(np.abs(curvature), 1e-9)), MAX_SPEED_LIMIT_MPS)


def ramped_speed_limit(s: np.ndarray, limit: np.ndarray, accel_mps2: float | None, decel_mps2: float) -> np.ndarray:
    """The highest speed profile (N,) [m/s] at or below ``limit`` (N,) [m/s] at arc lengths ``s`` (N,) [m,
    increasing] that changes along the path no faster than ``v dv/ds <= accel_mps2`` (speeding up out of a
    limit; None: at once) and ``-v dv/ds <= decel_mps2`` (slowing down before one), in two passes on v^2.

    Each pass is a running minimum: v^2(s_i) = min_j (limit_j^2 + 2 a |s_i - s_j|) over the points j behind
    (accelerating) or ahead (braking), vectorized as ``minimum.accumulate``."""
    v2 = np.asarray(limit, dtype=float) ** 2
    s = np.asarray(s, dtype=float)
    if accel_mps2 is not None:
        v2 = np.minimum(v2, 2.0 * accel_mps2 * s + np.minimum.accumulate(v2 - 2.0 * accel_mps2 * s))
    ahead = np.minimum.accumulate((v2 + 2.0 * decel_mps2 * s)[::-1])[::-1]
    return np.sqrt(np.maximum(np.minimum(v2, ahead - 2.0 * decel_mps2 * s), 0.0))


@dataclass(frozen=True)
class SpeedProfile:
    """Expected speed per road region [m/s]; a region left at ``None`` uses ``default_mps``."""

    default_mps: float = setting(8.0, ge=0.0, le=30.0, doc="expected speed everywhere not overridden [m/s]")
    entry_mps: float | None = setting(None, ge=0.0, le=30.0, doc="on the entry lane, before the stop line [m/s]")
    junction_mps: float | None = setting(None, ge=0.0, le=30.0, doc="inside the junction [m/s]")
    exit_mps: float | None = setting(None, ge=0.0, le=30.0, doc="on the exit lane [m/s]")
    max_lateral_accel_mps2: float | None = setting(
        2.0,
        gt=0.0,
        le=10.0,
        doc="curves: the expected speed is at most sqrt(this / curvature) [m/s^2], None = off. At the authors' "
        "constant 8 m/s the right turn (curvature 0.092 1/m) asks for 5.9 m/s^2 and the left for 2.9 m/s^2: "
        "the right-turn policy's comfort index was 3.5 against the paper's 1.84",
    )
    ramp_accel_mps2: float = setting(
        1.0,
        gt=0.0,
        le=10.0,
        doc="the expected speed changes along the path at most this fast, "
        "v dv/ds <= this [m/s^2]: slowing down before a curve, back up after it",
    )

    def speeds(self) -> tuple[float, float, float]:
        d = self.default_mps
        entry, junction, exit_ = (d if v is None else v for v in (self.entry_mps, self.junction_mps, self.exit_mps))
        return entry, junction, exit_

    def shape(self, s: np.ndarray, speed: np.ndarray, curvature: np.ndarray) -> np.ndarray:
        """Region speeds (N,) [m/s] at arc lengths ``s`` (N,) [m], limited in curves of ``curvature`` (N,) [1/m]:
        the curve limit sqrt(a_lat / curvature) is ramped at ``ramp_accel_mps2`` (a forward and a backward pass
        on v^2) before it caps the region speeds, which keep their own steps."""
        if self.max_lateral_accel_mps2 is None:
            return speed
        cap = curve_speed_limit(curvature, self.max_lateral_accel_mps2)
        return np.minimum(speed, ramped_speed_limit(s, cap, self.ramp_accel_mps2, self.ramp_accel_mps2))


@dataclass(frozen=True)
class PlannerSettings:
    """How candidate paths are built."""

    mode: Mode = setting("pregenerated", doc="pregenerated (map only) or realtime (start at the ego pose)")
    point_spacing_m: float = setting(0.1, gt=0.005, le=2.0, doc="distance between path points [m]")
    lead_in_m: float = setting(40.0, ge=0.0, le=500.0, doc="straight segment before the entry stop line [m]")
    lead_out_m: float = setting(40.0, ge=0.0, le=500.0, doc="straight segment after the exit line [m]")
    join_distance_m: float = setting(10.0, gt=0.5, le=100.0, doc="realtime: join the candidate this far ahead [m]")
    speed: SpeedProfile = setting(SpeedProfile())


def bezier(control: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic Bezier through 4 control points (4, 2) at parameters ``t`` (M,).

    Returns points (M, 2), first derivative (M, 2) and second derivative (M, 2) with respect to t.
    """
    p0, p1, p2, p3 = control
    t = np.asarray(t, dtype=float)[:, None]
    u = 1.0 - t
    pts = u**3 * p0 + 3 * t * u**2 * p1 + 3 * t**2 * u * p2 + t**3 * p3
    d1 = 3 * u**2 * (p1 - p0) + 6 * u * t * (p2 - p1) + 3 * t**2 * (p3 - p2)
    d2 = 6 * u * (p2 - 2 * p1 + p0) + 6 * t * (p3 - 2 * p2 + p1)
    return pts, d1, d2


def _compose(
    path_id: str,
    start: np.ndarray,
    d_in: np.ndarray,
    lead_in: float,
    control: np.ndarray,
    d_out: np.ndarray,
    lead_out: float,
    settings: PlannerSettings,
) -> Path:
    """Lead-in line ending at ``start``, Bezier ``control``, lead-out line: sampled evenly in arc length."""
    t_fine = np.linspace(0.0, 1.0, 4001)
    pts, _, _ = bezier(control, t_fine)
    s_fine = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    l_bez = float(s_fine[-1])
    total = lead_in + l_bez + lead_out
    n = max(2, int(round(total / settings.point_spacing_m)) + 1)
    s = np.linspace(0.0, total, n)
    xy = np.empty((n, 2))
    heading = np.empty(n)
    region = np.empty(n, dtype=int)

    m_in = s < lead_in
    xy[m_in] = start + d_in * (s[m_in] - lead_in)[:, None]
    heading[m_in] = math.atan2(d_in[1], d_in[0])
    region[m_in] = 0

    m_bez = (s >= lead_in) & (s <= lead_in + l_bez)
    t = np.interp(s[m_bez] - lead_in, s_fine, t_fine)
    p, d1, d2 = bezier(control, t)
    xy[m_bez] = p
    heading[m_bez] = np.arctan2(d1[:, 1], d1[:, 0])
    region[m_bez] = 1
    curvature = np.zeros(n)
    curvature[m_bez] = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1), 1e-9) ** 3

    m_out = s > lead_in + l_bez
    xy[m_out] = control[3] + d_out * (s[m_out] - lead_in - l_bez)[:, None]
    heading[m_out] = math.atan2(d_out[1], d_out[0])
    region[m_out] = 2

    speed = settings.speed.shape(s, np.asarray(settings.speed.speeds())[region], curvature)
    return Path(path_id, xy, heading, speed)


def candidate_id(task: str, exit_lane: str) -> str:
    return f"{task}:{exit_lane}"


def pregenerated_paths(scenario: Scenario, task: str, settings: PlannerSettings = PlannerSettings()) -> list[Path]:
    """The task's candidate paths from the map alone, one per exit lane, in the task's exit-lane order."""
    spec = scenario.task(task)
    entry = scenario.lanes[spec.entry_lane]
    e = spec.control_distance_m
    paths = []
    for exit_id in spec.exit_lanes:
        exit_lane = scenario.lanes[exit_id]
        p0, p3 = entry.end, exit_lane.start
        control = np.stack([p0, p0 + e * entry.direction, p3 - e * exit_lane.direction, p3])
        paths.append(
            _compose(
                candidate_id(task, exit_id),
                p0,
                entry.direction,
                settings.lead_in_m,
                control,
                exit_lane.direction,
                settings.lead_out_m,
                settings,
            )
        )
    return paths


def realtime_paths(
    scenario: Scenario, task: str, x: float, y: float, yaw: float, settings: PlannerSettings = PlannerSettings()
) -> list[Path]:
    """Candidate paths that start at the ego pose ``(x, y)`` [m], ``yaw`` [rad].

    Each joins its pregenerated candidate ``join_distance_m`` ahead of the ego's projection with a cubic
    Bezier tangent to the ego heading at the start and to the candidate at the join, then follows the
    candidate. An ego on a candidate gets that candidate back; one beside it gets a smooth way onto it
    instead of a chord across the lanes.
    """
    ego = np.array([[x, y]], dtype=float)
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    paths = []
    for base in pregenerated_paths(scenario, task, settings):
        q = base.query(ego[0])
        s_join = min(float(q.s) + settings.join_distance_m, base.length)
        p_joins, h_joins, _ = base.at_arc_length(np.array([s_join]))
        p_join, h_join = p_joins[0], float(h_joins[0])
        chord = float(np.linalg.norm(p_join - ego[0]))
        if chord < 2.0 * settings.point_spacing_m:
            raise ValueError(f"ego is at the end of candidate {base.id}; nothing to plan")
        e = chord / 3.0
        control = np.stack(
            [ego[0], ego[0] + e * heading, p_join - e * np.array([math.cos(h_join), math.sin(h_join)]), p_join]
        )
        t_fine = np.linspace(0.0, 1.0, 2001)
        pts, _, _ = bezier(control, t_fine)
        s_fine = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        n_bez = max(2, int(round(s_fine[-1] / settings.point_spacing_m)))
        t = np.interp(np.linspace(0.0, s_fine[-1], n_bez + 1)[:-1], s_fine, t_fine)
        xy_bez, d1, _ = bezier(control, t)
        h_bez = np.arctan2(d1[:, 1], d1[:, 0])
        _, _, v_bez = base.at_arc_length(np.linspace(float(q.s), s_join, n_bez + 1)[:-1])
        rest = base.s >= s_join
        xy = np.vstack([xy_bez, p_join[None], base.xy[rest][base.s[rest] > s_join + 1e-6]])
        hd = np.concatenate([h_bez, [h_join], base.heading[rest][base.s[rest] > s_join + 1e-6]])
        sp = np.concatenate(
            [v_bez, base.at_arc_length(np.array([s_join]))[2], base.speed[rest][base.s[rest] > s_join + 1e-6]]
        )
        joined = Path(base.id, xy, hd, sp)
        paths.append(joined.resample(max(2, int(round(joined.length / settings.point_spacing_m)) + 1)))
    return paths


def plan(
    scenario: Scenario,
    task: str,
    settings: PlannerSettings = PlannerSettings(),
    ego_pose: tuple[float, float, float] | None = None,
) -> list[Path]:
    """Candidate paths in the configured mode; ``realtime`` needs ``ego_pose = (x, y, yaw)``."""
    if settings.mode == "pregenerated":
        return pregenerated_paths(scenario, task, settings)
    if ego_pose is None:
        raise ValueError("realtime planning needs the ego pose")
    return realtime_paths(scenario, task, *ego_pose, settings)
