"""Ego-state fusion: RTK pose + CAN motion -> ``[p_x, p_y, v_lon, v_lat, phi, omega]`` (map frame, CG).

Functional core (no ROS). Sources:

* position and heading: RTK (antenna) -> CG pose with :func:`idc_bridge.geodesy.rtk_to_cg_pose`;
* ``v_lon``: CAN vehicle speed; ``omega``: CAN yaw rate;
* front-wheel angle ``delta``: CAN steering-wheel angle / steering ratio (:class:`CanMapping`);
* ``v_lat``: not measured on a production car; estimated (``lateral_velocity_model``):

  - ``steady_state`` (default): steady-state cornering of the SAME linear-tyre bicycle model as
    :func:`idc_control.vehicle.ego_step` (forces balanced, yaw moment zero), driven by the MEASURED yaw
    rate::

        v_lat = omega * (l_r + m * l_f * v_lon^2 / (L * k_r))      (k_r < 0 in the model's convention)

    At low speed it tends to the kinematic ``l_r * omega``; at speed the rear-axle slip makes it negative
    (the car points inside the turn), as in ``ego_step``.
  - ``kinematic``: ``v_lat = v_lon * tan(beta)``, ``beta = atan(l_r / L * tan(delta))`` (from the steering).
  - ``zero``.

* optional dead reckoning (``extrapolate``): the RTK pose is advanced from its receive time to ``now`` with
  the fused velocities (at most ``max_extrapolation_s``), so a 20 Hz RTK does not delay the pose.

The estimate is invalid (with a reason naming every failing source) when any message it uses is stale or
invalid, the RTK fix quality is not accepted, or a value is missing/non-finite; missing values are NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from idc_control.vehicle import VehicleParams
from idc_planning.scenario import GeodeticOrigin, wrap_angle
from idc_planning.settings import setting

from .can_interface import CanSnapshot
from .geodesy import LeverArm, rtk_to_cg_pose


@dataclass(frozen=True)
class FusionSettings:
    lever_arm: LeverArm = setting(LeverArm(), doc="GNSS antenna position relative to the CG (vehicle frame)")
    accepted_fix_quality: tuple[int, ...] = setting(
        (4,), doc="fix quality codes accepted (NMEA GGA: 4 = RTK fixed, 5 = RTK float)")
    lateral_velocity_model: Literal["steady_state", "kinematic", "zero"] = setting(
        "steady_state", doc="v_lat estimate: steady_state (from yaw rate), kinematic (from steering), zero")
    extrapolate: bool = setting(True, doc="dead-reckon the RTK pose from its receive time to now")
    max_extrapolation_s: float = setting(0.25, ge=0.0, le=2.0, doc="longest dead-reckoning interval [s]")


@dataclass(frozen=True)
class EgoEstimate:
    state: np.ndarray  # [p_x, p_y, v_lon, v_lat, phi, omega]; NaN where missing
    stamp: float  # time the state refers to (clock of the receiver)
    valid: bool
    reason: str  # "ok" or the failing sources, '; '-separated
    front_wheel_angle: float = math.nan  # [rad]


def front_wheel_angle(steering_wheel_angle: float, steering_ratio: float) -> float:
    """Steering-wheel angle [rad] -> front-wheel angle [rad]."""
    return steering_wheel_angle / steering_ratio


def lateral_velocity(v_lon: float, omega: float, delta: float, params: VehicleParams,
                     model: str = "steady_state") -> float:
    """Estimated lateral velocity of the CG [m/s] (see the module doc for the models)."""
    if model == "steady_state":
        return omega * (params.l_r + params.mass * params.l_f * v_lon * v_lon / (params.wheelbase * params.k_r))
    if model == "kinematic":
        return v_lon * params.l_r / params.wheelbase * math.tan(delta)
    if model == "zero":
        return 0.0
    raise ValueError(f"unknown lateral velocity model {model!r}")


def extrapolate(state: np.ndarray, dt: float) -> np.ndarray:
    """Advance the pose by ``dt`` at constant body velocities and yaw rate (midpoint heading)."""
    x = np.array(state, dtype=float)
    phi_mid = x[4] + 0.5 * dt * x[5]
    c, s = math.cos(phi_mid), math.sin(phi_mid)
    x[0] += dt * (x[2] * c - x[3] * s)
    x[1] += dt * (x[2] * s + x[3] * c)
    x[4] = wrap_angle(x[4] + dt * x[5])
    return x


_SOURCES = ("speed", "yaw_rate", "steering_wheel_angle", "latitude", "longitude", "heading", "altitude",
            "fix_quality")


def ego_from_snapshot(snap: CanSnapshot, origin: GeodeticOrigin, steering_ratio: float,
                      params: VehicleParams = VehicleParams(),
                      settings: FusionSettings = FusionSettings()) -> EgoEstimate:
    """Fuse the receiver's latest values into the ego state (pure function of its arguments)."""
    reasons: list[str] = []
    seen: set[str] = set()
    q = snap.quantities
    for name in _SOURCES:
        msg = snap.quantity_message.get(name)
        if msg is None:
            if name in ("altitude", "fix_quality"):
                continue  # optional: not provided by this car
            reasons.append(f"{name}: not mapped")
            continue
        st = snap.status_of(name)
        if not st.valid and msg not in seen:
            reasons.append(st.reason)
        seen.add(msg)
        if name not in q:
            reasons.append(f"{name}: no value")
    get = lambda k: float(q.get(k, math.nan))  # noqa: E731
    if "fix_quality" in snap.quantity_message and "fix_quality" in q:
        fix = int(q["fix_quality"])
        if fix not in settings.accepted_fix_quality:
            reasons.append(f"RTK fix quality {fix} not accepted (need {list(settings.accepted_fix_quality)})")
    v, w, sw = get("speed"), get("yaw_rate"), get("steering_wheel_angle")
    delta = front_wheel_angle(sw, steering_ratio)
    lat, lon, heading = get("latitude"), get("longitude"), get("heading")
    alt = float(q.get("altitude", origin.altitude_m))
    if all(math.isfinite(t) for t in (lat, lon, heading, alt)):
        x, y, phi = rtk_to_cg_pose(lat, lon, alt, heading, origin, settings.lever_arm)
    else:
        x = y = phi = math.nan
    vy = lateral_velocity(v, w, delta, params, settings.lateral_velocity_model)
    state = np.array([x, y, v, vy, phi, w], dtype=float)
    stamp = min((snap.stamps[k] for k in ("latitude", "heading") if k in snap.stamps), default=snap.now)
    if settings.extrapolate and np.all(np.isfinite(state)):
        dt = min(max(0.0, snap.now - stamp), settings.max_extrapolation_s)
        state = extrapolate(state, dt)
        stamp = stamp + dt
    if not np.all(np.isfinite(state)) and not reasons:
        reasons.append("non-finite ego state")
    return EgoEstimate(state, stamp, not reasons, "; ".join(reasons) if reasons else "ok", delta)


class EgoFusion:
    """Holds the configuration and the latest estimate; ``update(snapshot)`` fuses a receiver snapshot."""

    def __init__(self, origin: GeodeticOrigin, steering_ratio: float, params: VehicleParams = VehicleParams(),
                 settings: FusionSettings = FusionSettings()) -> None:
        self.origin = origin
        self.steering_ratio = steering_ratio
        self.params = params
        self.settings = settings
        self.latest: EgoEstimate | None = None
        self.snapshot: CanSnapshot | None = None

    def update(self, snap: CanSnapshot) -> EgoEstimate:
        self.snapshot = snap
        self.latest = ego_from_snapshot(snap, self.origin, self.steering_ratio, self.params, self.settings)
        return self.latest
