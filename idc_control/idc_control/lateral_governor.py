"""Lateral acceleration governor: caps the actor's acceleration so that the ego enters curves no faster than a
lateral acceleration allows, and its front-wheel angle so that it turns no tighter than that allows.

The planner's expected speed already slows down for curves (:class:`~idc_planning.planner.SpeedProfile`),
but the actor trades tracking that speed against getting out of the way of crossing traffic and may take a
curve faster than the reference. The governor is a ceiling, never a floor: it lowers the acceleration
command where the speed ``preview_s`` ahead would exceed the curve limit sqrt(a_lat / |curvature|) of the
chosen path (braked into at ``decel_mps2``), and otherwise leaves the actor's command alone. Braking for
traffic, and the safety shield after it, are untouched. The steering is held to the steady-state kinematic
bound v^2 tan(delta) / L <= a_lat, but never below what the chosen path's curvature needs here: the left-turn
policies' largest lateral accelerations come from turning tighter than the path (yaw rate 0.5-0.75 rad/s at
6.7 m/s where the path asks 0.3), not from speed. Off (``lateral_accel_mps2 = 0``) by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from idc_planning.path import Path
from idc_planning.planner import curve_speed_limit, ramped_speed_limit
from idc_planning.settings import setting


@dataclass(frozen=True)
class GovernorSettings:
    lateral_accel_mps2: float = setting(
        0.0, ge=0.0, le=10.0, doc="lateral acceleration the ego may reach in curves of the chosen path [m/s^2]; "
                                  "0 = governor off")
    decel_mps2: float = setting(2.0, gt=0.0, le=10.0,
                                doc="the curve limit is approached braking at most this hard [m/s^2]; the "
                                    "governor never asks for stronger braking")
    preview_s: float = setting(1.0, gt=0.0, le=5.0,
                               doc="the speed limit is read this far ahead along the path (at the present speed) "
                                   "and reached over this long [s]")

    @property
    def enabled(self) -> bool:
        return self.lateral_accel_mps2 > 0.0


def speed_ceiling(path: Path, settings: GovernorSettings) -> np.ndarray:
    """Per point of ``path`` (N,) [m/s]: the highest speed from which the ego can still slow down, at
    ``settings.decel_mps2``, to every curve limit ahead."""
    limit = curve_speed_limit(path.curvature, settings.lateral_accel_mps2)
    return ramped_speed_limit(path.s, limit, None, settings.decel_mps2)


def governed_acceleration(accel_mps2: float, speed_mps: float, s_m: float, path_s: np.ndarray,
                          ceiling_mps: np.ndarray, settings: GovernorSettings) -> float:
    """The acceleration command [m/s^2] at arc length ``s_m`` [m] and speed ``speed_mps`` [m/s]: ``accel_mps2``,
    or less where the ceiling (``ceiling_mps`` at ``path_s``, from :func:`speed_ceiling`) ``preview_s`` ahead
    is below the speed: (ceiling - speed) / preview_s, not below -decel_mps2."""
    ahead = s_m + max(speed_mps, 0.0) * settings.preview_s
    cap = (float(np.interp(ahead, path_s, ceiling_mps)) - speed_mps) / settings.preview_s
    return min(accel_mps2, max(cap, -settings.decel_mps2))


def governed_steering(delta_rad: float, speed_mps: float, path_curvature: float, wheelbase_m: float,
                      settings: GovernorSettings) -> float:
    """The front-wheel angle [rad]: ``delta_rad`` clipped to +-atan(a_lat L / v^2) (``wheelbase_m`` L [m],
    ``speed_mps`` v [m/s]), a bound never tighter than the angle the path's curvature here [1/m] needs."""
    need = math.atan(wheelbase_m * abs(path_curvature))
    bound = max(math.atan(settings.lateral_accel_mps2 * wheelbase_m / max(speed_mps * speed_mps, 1e-6)), need)
    return min(max(delta_rad, -bound), bound)
