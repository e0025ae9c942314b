"""RTK (WGS-84) <-> map frame, GNSS heading <-> yaw, antenna lever arm."""

from __future__ import annotations

import math

import pymap3d
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from idc_bridge.geodesy import (
    LeverArm,
    cg_pose_to_rtk,
    geodetic_to_map,
    gnss_heading_to_yaw,
    map_to_geodetic,
    rtk_to_cg_pose,
    yaw_to_gnss_heading,
)
from idc_planning.scenario import GeodeticOrigin

ORIGIN = GeodeticOrigin(latitude_deg=31.137, longitude_deg=120.585, altitude_m=12.0)


def test_origin_of_the_scenario(crossroad):
    o = crossroad.spec.geodetic_origin
    x, y, z = geodetic_to_map(o.latitude_deg, o.longitude_deg, o.altitude_m, o)
    assert (x, y, z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_known_offsets():
    x, y, _ = geodetic_to_map(ORIGIN.latitude_deg + 0.001, ORIGIN.longitude_deg, ORIGIN.altitude_m, ORIGIN)
    assert abs(x) < 1e-6 and 110.8 < y < 111.0  # one milli-degree of latitude at 31 deg N: 110.9 m
    x, y, _ = geodetic_to_map(ORIGIN.latitude_deg, ORIGIN.longitude_deg + 0.001, ORIGIN.altitude_m, ORIGIN)
    # one milli-degree of longitude: ~111.32 m * cos(31.137 deg) = 95.3 m east (y: tiny curvature term)
    assert x == pytest.approx(111.32 * math.cos(math.radians(ORIGIN.latitude_deg)), rel=2e-3) and abs(y) < 1e-3


def test_pymap3d_round_trip():
    for x, y, z in ((0.0, 0.0, 0.0), (123.4, -567.8, 1.5), (-1500.0, 900.0, -3.0)):
        lat, lon, alt = map_to_geodetic(x, y, z, ORIGIN)
        assert geodetic_to_map(lat, lon, alt, ORIGIN) == pytest.approx((x, y, z), abs=1e-6)
        assert (lat, lon, alt) == pytest.approx(pymap3d.enu2geodetic(x, y, z, 31.137, 120.585, 12.0))


@pytest.mark.parametrize(
    "heading, yaw",
    [
        (0.0, math.pi / 2),
        (90.0, 0.0),
        (180.0, -math.pi / 2),
        (270.0, math.pi),
        (45.0, math.pi / 4),
        (359.0, math.radians(91.0)),
        (-90.0, math.pi),
        (450.0, 0.0),
    ],
)
def test_heading_to_yaw(heading, yaw):
    assert gnss_heading_to_yaw(heading) == pytest.approx(yaw, abs=1e-12)


@hsettings(max_examples=200, deadline=None)
@given(st.floats(-10.0, 10.0))
def test_yaw_heading_round_trip(yaw):
    h = yaw_to_gnss_heading(yaw)
    assert 0.0 <= h < 360.0
    back = gnss_heading_to_yaw(h)
    assert -math.pi < back <= math.pi
    assert math.cos(back - yaw) == pytest.approx(1.0, abs=1e-12)


def test_lever_arm_rotation():
    lat, lon, alt = map_to_geodetic(10.0, 20.0, 0.0, ORIGIN)
    # facing east (GNSS 90 deg), antenna 1 m ahead and 0.5 m left of the CG: CG 1 m west, 0.5 m south of it
    x, y, yaw = rtk_to_cg_pose(lat, lon, alt, 90.0, ORIGIN, LeverArm(forward_m=1.0, left_m=0.5))
    assert (x, y, yaw) == pytest.approx((9.0, 19.5, 0.0), abs=1e-6)
    # facing north: ahead = +y, left = -x
    x, y, yaw = rtk_to_cg_pose(lat, lon, alt, 0.0, ORIGIN, LeverArm(forward_m=1.0, left_m=0.5))
    assert (x, y, yaw) == pytest.approx((10.5, 19.0, math.pi / 2), abs=1e-6)


@hsettings(max_examples=100, deadline=None)
@given(
    st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-math.pi, math.pi), st.floats(-3, 3), st.floats(-1.5, 1.5)
)
def test_cg_rtk_round_trip(x, y, yaw, fwd, left):
    arm = LeverArm(forward_m=fwd, left_m=left)
    lat, lon, alt, heading = cg_pose_to_rtk(x, y, yaw, ORIGIN, arm)
    x2, y2, yaw2 = rtk_to_cg_pose(lat, lon, alt, heading, ORIGIN, arm)
    assert (x2, y2) == pytest.approx((x, y), abs=1e-6)
    assert math.cos(yaw2 - yaw) == pytest.approx(1.0, abs=1e-12)
