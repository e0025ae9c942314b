"""RTK (WGS-84) <-> map frame, and the antenna-to-CG lever arm (functional core: no ROS).

The ``map`` frame is the local East-North-Up tangent plane at the scenario's geodetic origin
(``scenario.spec.geodetic_origin``): x east, y north (docs/ARCHITECTURE.md). Geodetic <-> ENU uses pymap3d on the
WGS-84 ellipsoid.

GNSS receivers report a heading in degrees, 0 = north, clockwise; the map frame uses a yaw in radians,
counter-clockwise from +x (east), wrapped to (-pi, pi]. :func:`gnss_heading_to_yaw` /
:func:`yaw_to_gnss_heading` are the only conversion between the two.

The antenna is not at the centre of gravity: :class:`LeverArm` is the antenna position relative to the CG in
the vehicle frame (forward, left) [m]. :func:`rtk_to_cg_pose` (car -> stack) and :func:`cg_pose_to_rtk`
(simulated car -> RTK frames) are the one place it is applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from idc_planning.scenario import GeodeticOrigin, wrap_angle
from idc_planning.settings import setting


@dataclass(frozen=True)
class LeverArm:
    """Position of the (primary) GNSS antenna relative to the CG, in the vehicle frame."""

    forward_m: float = setting(0.0, ge=-10.0, le=10.0, doc="antenna ahead of the CG [m]")
    left_m: float = setting(0.0, ge=-5.0, le=5.0, doc="antenna left of the CG [m]")


def gnss_heading_to_yaw(heading_deg: float) -> float:
    """GNSS heading (deg, 0 = north, clockwise) -> map yaw (rad, CCW from +x east, in (-pi, pi])."""
    return float(wrap_angle(math.radians(90.0 - float(heading_deg))))


def yaw_to_gnss_heading(yaw_rad: float) -> float:
    """Map yaw (rad, CCW from east) -> GNSS heading in [0, 360) deg (0 = north, clockwise)."""
    h = (90.0 - math.degrees(float(yaw_rad))) % 360.0
    return 0.0 if h >= 360.0 else h  # float modulo can return 360.0 for tiny negatives


def geodetic_to_map(lat_deg: float, lon_deg: float, alt_m: float, origin: GeodeticOrigin) -> tuple[float, float, float]:
    """WGS-84 (deg, deg, ellipsoidal m) -> (x east, y north, z up) [m] in the map frame."""
    e, n, u = pymap3d.geodetic2enu(
        lat_deg, lon_deg, alt_m, origin.latitude_deg, origin.longitude_deg, origin.altitude_m
    )
    return float(e), float(n), float(u)


def map_to_geodetic(x: float, y: float, z: float, origin: GeodeticOrigin) -> tuple[float, float, float]:
    """(x east, y north, z up) [m] in the map frame -> WGS-84 (lat deg, lon deg, ellipsoidal height m)."""
    lat, lon, alt = pymap3d.enu2geodetic(x, y, z, origin.latitude_deg, origin.longitude_deg, origin.altitude_m)
    return float(lat), float(lon), float(alt)


def _arm_in_map(yaw: float, lever_arm: LeverArm) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return lever_arm.forward_m * c - lever_arm.left_m * s, lever_arm.forward_m * s + lever_arm.left_m * c


def rtk_to_cg_pose(
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    heading_deg: float,
    origin: GeodeticOrigin,
    lever_arm: LeverArm = LeverArm(),
) -> tuple[float, float, float]:
    """Antenna fix + GNSS heading -> CG pose ``(x, y, yaw)`` in the map frame (m, m, rad)."""
    e, n, _ = geodetic_to_map(lat_deg, lon_deg, alt_m, origin)
    yaw = gnss_heading_to_yaw(heading_deg)
    dx, dy = _arm_in_map(yaw, lever_arm)
    return e - dx, n - dy, yaw


def cg_pose_to_rtk(
    x: float, y: float, yaw: float, origin: GeodeticOrigin, lever_arm: LeverArm = LeverArm(), z: float = 0.0
) -> tuple[float, float, float, float]:
    """CG pose in the map frame -> what the antenna reports: ``(lat_deg, lon_deg, alt_m, heading_deg)``.

    ``z`` is the antenna height above the origin's tangent plane [m]. Inverse of :func:`rtk_to_cg_pose`.
    """
    dx, dy = _arm_in_map(yaw, lever_arm)
    lat, lon, alt = map_to_geodetic(x + dx, y + dy, z, origin)
    return lat, lon, alt, yaw_to_gnss_heading(yaw)
