"""Tracking utility l(s, u) of the OCP (seed paper eq. 1) with two weight presets.

``l = w_p dp^2 + w_v dv^2 + w_vlat v_lat^2 + w_phi dphi^2 + w_omega omega^2 + w_delta delta^2 + w_a a^2
+ w_alat (v_lon omega)^2`` with ``dp`` the lateral error to the path, ``dv`` the speed error, ``dphi`` the
heading error [rad]; ``v_lon omega`` is the lateral (centripetal) acceleration, the larger half of the
comfort index (docs/ARCHITECTURE.md). Neither preset weights it (0); training can
(``TrainConfig.lateral_accel_weight``).

* ``authors`` (default): what the authors trained with (docs/ARCHITECTURE.md): 0.05 dv^2 + 0.8 dp^2 + 30 dphi^2 +
  0.02 omega^2 + 5 delta^2 + 0.05 a^2. Chosen because it is the tuning that produced the paper's results.
* ``paper``: Q = diag(0.04, 0.04, 0.01, 0.01, 0.1, 0.02), R = diag(0.1, 0.005) on
  [p_x, p_y, v_lon, v_lat, phi, omega] and [delta, a]; with the reference the closest point, the
  position error is the lateral error, so w_p = 0.04.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from idc_planning.settings import setting

PRESETS = {
    "authors": dict(w_p=0.8, w_v=0.05, w_vlat=0.0, w_phi=30.0, w_omega=0.02, w_delta=5.0, w_a=0.05),
    "paper": dict(w_p=0.04, w_v=0.01, w_vlat=0.01, w_phi=0.1, w_omega=0.02, w_delta=0.1, w_a=0.005),
}


@dataclass(frozen=True)
class CostWeights:
    w_p: float = setting(0.8, ge=0.0, doc="lateral error [1/m^2]")
    w_v: float = setting(0.05, ge=0.0, doc="speed error [s^2/m^2]")
    w_vlat: float = setting(0.0, ge=0.0, doc="lateral velocity [s^2/m^2]")
    w_phi: float = setting(30.0, ge=0.0, doc="heading error [1/rad^2]")
    w_omega: float = setting(0.02, ge=0.0, doc="yaw rate [s^2/rad^2]")
    w_delta: float = setting(5.0, ge=0.0, doc="front-wheel angle [1/rad^2]")
    w_a: float = setting(0.05, ge=0.0, doc="acceleration [s^4/m^2]")
    w_alat: float = setting(0.0, ge=0.0, doc="lateral acceleration v_lon * omega [s^4/m^2]")

    @classmethod
    def preset(cls, name: Literal["authors", "paper"]) -> "CostWeights":
        return cls(**PRESETS[name])


def stage_cost(ego: Any, u: Any, delta_p: Any, delta_phi: Any, delta_v: Any, w: CostWeights) -> Any:
    """l(s, u) (...,) for ego states (..., 6), physical controls (..., 2) and the path errors (...,)."""
    return (
        w.w_p * delta_p**2
        + w.w_v * delta_v**2
        + w.w_vlat * ego[..., 3] ** 2
        + w.w_phi * delta_phi**2
        + w.w_omega * ego[..., 5] ** 2
        + w.w_delta * u[..., 0] ** 2
        + w.w_a * u[..., 1] ** 2
        + w.w_alat * (ego[..., 2] * ego[..., 5]) ** 2
    )
