"""Lateral acceleration governor: caps the actor's acceleration so that the ego enters curves no faster than a
lateral acceleration allows, and its front-wheel angle so that it turns no tighter than that allows.

The planner's expected speed already slows down for curves (:class:`~idc_planning.planner.SpeedProfile`),
but the actor trades tracking that speed against getting out of the way of crossing traffic and may take a
curve faster than the reference. The governor is a ceiling, never a floor: it lowers the acceleration
command where the speed ``preview_s`` ahead would exceed the curve limit sqrt(a_lat / |curvature|) of the
chosen path (braked into at ``decel_mps2``), and otherwise leaves the actor's command alone. Braking for
traffic, and the safety shield after it, are untouched. The steering is held to the steady-state kinematic
bound v^2 tan(delta) / L <= a_lat, but never below what it takes to follow the chosen path's curvature here and
steer back onto the path (a pure-pursuit arc), since a bound of the path's curvature alone would take away
the correction of a lateral error. On by default at 2 m/s^2 for every task (:attr:`GovernorSettings.tasks`);
``lateral_accel_mps2 = 0`` turns it off. Why these defaults:
docs/DESIGN_CHOICES.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from idc_planning.path import Path
from idc_planning.planner import curve_speed_limit, ramped_speed_limit
from idc_planning.settings import setting

MIN_LOOKAHEAD_M = 3.0  # the correction arc's shortest lookahead: at walking pace a longer one would not turn back


@dataclass(frozen=True)
class GovernorSettings:
    lateral_accel_mps2: float = setting(
        2.0,
        ge=0.0,
        le=10.0,
        doc="lateral acceleration the ego may reach in curves of the chosen path [m/s^2]; "
        "0 = governor off. 2.0: the planner's own curve limit",
    )
    decel_mps2: float = setting(
        2.0,
        gt=0.0,
        le=10.0,
        doc="the curve limit is approached braking at most this hard [m/s^2]; the "
        "governor never asks for stronger braking",
    )
    preview_s: float = setting(
        1.0,
        gt=0.0,
        le=5.0,
        doc="the speed limit is read this far ahead along the path (at the present speed) "
        "and reached over this long [s]",
    )

    tasks: tuple[str, ...] = setting(
        ("left", "straight", "right"),
        doc="tasks the governor acts on (with lateral_accel_mps2 > 0): those whose policy was validated with it "
        "(docs/models/)",
    )

    def enabled_for(self, task: str) -> bool:
        """Whether the governor acts on ``task``."""
        return self.lateral_accel_mps2 > 0.0 and task in self.tasks


def speed_ceiling(path: Path, settings: GovernorSettings) -> np.ndarray:
    """Per point of ``path`` (N,) [m/s]: the highest speed from which the ego can still slow down, at
    ``settings.decel_mps2``, to every curve limit ahead."""
    limit = curve_speed_limit(path.curvature, settings.lateral_accel_mps2)
    return ramped_speed_limit(path.s, limit, None, settings.decel_mps2)


def governed_acceleration(
    accel_mps2: float,
    speed_mps: float,
    s_m: float,
    path_s: np.ndarray,
    ceiling_mps: np.ndarray,
    settings: GovernorSettings,
) -> float:
    """The acceleration command [m/s^2] at arc length ``s_m`` [m] and speed ``speed_mps`` [m/s]: ``accel_mps2``,
    or less where the ceiling (``ceiling_mps`` at ``path_s``, from :func:`speed_ceiling`) ``preview_s`` ahead
    is below the speed: (ceiling - speed) / preview_s, not below -decel_mps2."""
    ahead = s_m + max(speed_mps, 0.0) * settings.preview_s
    cap = (float(np.interp(ahead, path_s, ceiling_mps)) - speed_mps) / settings.preview_s
    return min(accel_mps2, max(cap, -settings.decel_mps2))


def pursuit_steering(
    speed_mps: float,
    path_curvature: float,
    lateral_error_m: float,
    heading_error_rad: float,
    wheelbase_m: float,
    lookahead_s: float,
) -> float:
    """The front-wheel angle [rad, > 0 = left] that follows the path's curvature here [1/m] and steers back onto
    the path: a pure-pursuit arc to the path point ``lookahead_s`` ahead at the present speed (at least
    :data:`MIN_LOOKAHEAD_M`). ``lateral_error_m`` > 0 when the ego is left of the path, ``heading_error_rad`` > 0
    when it points left of it; both turn the arc to the right."""
    lookahead = max(speed_mps * lookahead_s, MIN_LOOKAHEAD_M)
    offset = -(lateral_error_m + lookahead * math.sin(heading_error_rad))  # the target's lateral offset [m]
    return math.atan(wheelbase_m * (path_curvature + 2.0 * offset / lookahead**2))


def path_steering_need(
    speed_mps: float,
    path_curvature: float,
    lateral_error_m: float,
    heading_error_rad: float,
    wheelbase_m: float,
    settings: GovernorSettings,
) -> float:
    """The front-wheel angle [rad, >= 0] the governor always allows: the size of :func:`pursuit_steering` with
    ``preview_s`` as lookahead. An ego that cuts inside a left turn is allowed less, one that has drifted out
    of it more, and on a straight road a lateral correction is always allowed."""
    return abs(
        pursuit_steering(speed_mps, path_curvature, lateral_error_m, heading_error_rad, wheelbase_m, settings.preview_s)
    )


def governed_steering(
    delta_rad: float, speed_mps: float, need_rad: float, wheelbase_m: float, settings: GovernorSettings
) -> float:
    """The front-wheel angle [rad]: ``delta_rad`` clipped to +-atan(a_lat L / v^2) (``wheelbase_m`` L [m],
    ``speed_mps`` v [m/s]), a bound never tighter than ``need_rad`` (:func:`path_steering_need`)."""
    bound = max(math.atan(settings.lateral_accel_mps2 * wheelbase_m / max(speed_mps * speed_mps, 1e-6)), need_rad)
    return min(max(delta_rad, -bound), bound)
