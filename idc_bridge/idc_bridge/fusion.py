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
invalid, the RTK fix quality is not accepted, latitude and longitude come from different fixes (their
messages' counters differ), or a value is missing/non-finite; missing values are NaN.

Plausibility (:class:`EgoFusion`): the pose is dead-reckoned from the last accepted RTK fix with the fused
velocities, and each new fix is compared with that prediction. A fix further from it than
``max_position_jump_m`` (plus ``drift_per_metre`` of the distance dead-reckoned since the last accepted fix)
or ``max_heading_jump_rad`` is rejected, counted (``rtk_jump``) and reported, and not fused: the estimate goes
on from the prediction, valid for ``max_extrapolation_s`` after the last accepted fix, then invalid ("no
plausible RTK fix"). Only a plausible fix makes it valid again: a receiver that stays away from the
prediction (a spoofer that took over the RTK messages, or a wrong fix) keeps the pose invalid, and the car
stopped, until the true position is back or the bridge is restarted. Only the first fix after start anchors
the pose unchecked: a fix after a gap (the receiver was silent, or the fusion not asked) is checked against the
pose dead-reckoned over the gap with the latest motion, so an attacker gains nothing by waiting for, or causing,
a gap. A dead reckoning that drifted further than the allowance (a long outage while turning) keeps the pose
lost until the bridge is restarted: the car stops rather than trust an unverifiable fix.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace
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
        (4,), doc="fix quality codes accepted (NMEA GGA: 4 = RTK fixed, 5 = RTK float)"
    )
    lateral_velocity_model: Literal["steady_state", "kinematic", "zero"] = setting(
        "steady_state", doc="v_lat estimate: steady_state (from yaw rate), kinematic (from steering), zero"
    )
    extrapolate: bool = setting(True, doc="dead-reckon the RTK pose from its receive time to now")
    max_extrapolation_s: float = setting(0.25, ge=0.0, le=2.0, doc="longest dead-reckoning interval [s]")
    max_position_jump_m: float = setting(
        1.0, gt=0.0, le=100.0, doc="an RTK fix further than this from the predicted position is rejected [m]"
    )
    max_heading_jump_rad: float = setting(
        0.15, gt=0.0, le=math.pi, doc="an RTK heading further than this from the predicted one is rejected [rad]"
    )
    drift_per_metre: float = setting(
        0.05, ge=0.0, le=1.0, doc="allowed dead-reckoning drift per metre driven since the last accepted fix [m/m]"
    )


@dataclass(frozen=True)
class EgoEstimate:
    state: np.ndarray  # [p_x, p_y, v_lon, v_lat, phi, omega]; NaN where missing
    stamp: float  # time the state refers to (clock of the receiver)
    valid: bool
    reason: str  # "ok" or the failing sources, '; '-separated
    front_wheel_angle: float = math.nan  # [rad]
    note: str = ""  # what the plausibility check did with the latest fix ("" = accepted)


def front_wheel_angle(steering_wheel_angle: float, steering_ratio: float) -> float:
    """Steering-wheel angle [rad] -> front-wheel angle [rad]."""
    return steering_wheel_angle / steering_ratio


def lateral_velocity(
    v_lon: float, omega: float, delta: float, params: VehicleParams, model: str = "steady_state"
) -> float:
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


_SOURCES = ("speed", "yaw_rate", "steering_wheel_angle", "latitude", "longitude", "heading", "altitude", "fix_quality")


def ego_from_snapshot(
    snap: CanSnapshot,
    origin: GeodeticOrigin,
    steering_ratio: float,
    params: VehicleParams = VehicleParams(),
    settings: FusionSettings = FusionSettings(),
) -> EgoEstimate:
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
    lat_msg, lon_msg = snap.quantity_message.get("latitude"), snap.quantity_message.get("longitude")
    if (
        lat_msg != lon_msg
        and lat_msg in snap.counters
        and lon_msg in snap.counters
        and snap.counters[lat_msg] != snap.counters[lon_msg]
    ):
        reasons.append(
            f"latitude ({lat_msg} counter {snap.counters[lat_msg]}) and longitude ({lon_msg} counter "
            f"{snap.counters[lon_msg]}) are from different fixes"
        )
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


def fix_innovation(fix: np.ndarray, predicted: np.ndarray) -> tuple[float, float]:
    """Distance [m] and absolute heading difference [rad] of an RTK fix pose from the predicted pose."""
    return (
        math.hypot(fix[0] - predicted[0], fix[1] - predicted[1]),
        abs(wrap_angle(float(fix[4]) - float(predicted[4]))),
    )


class EgoFusion:
    """Fuses receiver snapshots (``update``) with the plausibility check of every new RTK fix (module doc).

    ``rejected`` counts the fixes refused (``rtk_jump``); ``last_rejection`` says why the latest was."""

    def __init__(
        self,
        origin: GeodeticOrigin,
        steering_ratio: float,
        params: VehicleParams = VehicleParams(),
        settings: FusionSettings = FusionSettings(),
    ) -> None:
        self.origin = origin
        self.steering_ratio = steering_ratio
        self.params = params
        self.settings = settings
        self._at_fix = replace(settings, extrapolate=False)
        self.latest: EgoEstimate | None = None
        self.snapshot: CanSnapshot | None = None
        self.rejected: Counter[str] = Counter()
        self.last_rejection: str | None = None
        self._pred: np.ndarray | None = None  # dead-reckoned pose [x, y, phi] at ``_pred_stamp``
        self._pred_stamp = -math.inf
        self._accepted_stamp = -math.inf  # stamp of the last accepted fix
        self._driven = 0.0  # distance dead-reckoned since the last accepted fix [m]
        self._fix_stamp: float | None = None  # stamp of the last fix checked
        self._note = ""  # the latest fix's rejection ("" = accepted)

    def _predict(self, raw: EgoEstimate, stamp: float) -> np.ndarray:
        """The dead-reckoned state at ``stamp``, with the latest motion of ``raw``."""
        state = raw.state.copy()
        state[[0, 1, 4]] = self._pred
        return extrapolate(state, max(0.0, stamp - self._pred_stamp))

    def update(self, snap: CanSnapshot) -> EgoEstimate:
        s = self.settings
        self.snapshot = snap
        raw = ego_from_snapshot(snap, self.origin, self.steering_ratio, self.params, self._at_fix)
        if not raw.valid:
            self.latest = raw
            return raw
        if raw.stamp != self._fix_stamp:
            self._fix_stamp = raw.stamp
            self._check_fix(raw)
        since = raw.stamp - self._accepted_stamp
        if since > s.max_extrapolation_s + 1e-9:
            self.latest = EgoEstimate(
                np.full(6, math.nan),
                snap.now,
                False,
                f"no plausible RTK fix for {since:.3f} s: {self._note}",
                raw.front_wheel_angle,
                self._note,
            )
            return self.latest
        stamp = self._pred_stamp
        state = self._predict(raw, stamp)
        dt = min(max(0.0, snap.now - stamp), s.max_extrapolation_s) if s.extrapolate else 0.0
        if dt > 0.0:
            state = extrapolate(state, dt)
        self.latest = EgoEstimate(state, stamp + dt, True, "ok", raw.front_wheel_angle, self._note)
        return self.latest

    def _check_fix(self, raw: EgoEstimate) -> None:
        s = self.settings
        if self._pred is not None:  # every fix but the first is checked, after a gap too (module doc)
            pred = self._predict(raw, raw.stamp)
            self._driven += math.hypot(pred[0] - self._pred[0], pred[1] - self._pred[1])
            self._pred, self._pred_stamp = pred[[0, 1, 4]], raw.stamp
            dist, dphi = fix_innovation(raw.state, pred)
            limit = s.max_position_jump_m + s.drift_per_metre * self._driven
            if dist > limit or dphi > s.max_heading_jump_rad:
                self.rejected["rtk_jump"] += 1
                self._note = self.last_rejection = (
                    f"RTK fix rejected: {dist:.2f} m / {math.degrees(dphi):.1f} deg from the prediction "
                    f"(limits {limit:.2f} m / {math.degrees(s.max_heading_jump_rad):.1f} deg)"
                )
                return
        self._pred, self._pred_stamp = raw.state[[0, 1, 4]].copy(), raw.stamp
        self._accepted_stamp, self._driven, self._note = raw.stamp, 0.0, ""
