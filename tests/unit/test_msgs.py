"""Message mappings round-trip and reject malformed messages with a clear error."""

import math

import numpy as np
import pytest
from sensor_msgs.msg import PointField

from idc_control.msgs import (
    MessageError,
    decode_command,
    decode_ego_state,
    decode_lights,
    decode_vehicles,
    encode_command,
    encode_ego_state,
    encode_lights,
    encode_vehicles,
)
from idc_control.situation import VehicleArrays


def test_ego_state_round_trip():
    ego = np.array([1.5, -40.25, 6.5, 0.12, -2.9, 0.3])
    np.testing.assert_allclose(decode_ego_state(encode_ego_state(ego)), ego, atol=1e-12)
    msg = encode_ego_state(ego)
    msg.header.frame_id = "odom"
    with pytest.raises(MessageError, match="frame 'odom'"):
        decode_ego_state(msg)


def test_vehicles_round_trip_and_field_lookup_by_name():
    v = VehicleArrays(
        np.array([1.0, -2.0]),
        np.array([3.0, 4.5]),
        np.array([0.5, -3.0]),
        np.array([7.0, 0.0]),
        np.array([3, 11]),
        np.array([4.8, 5.0]),
        np.array([2.0, 1.9]),
        ["a", "b"],
    )
    out = decode_vehicles(encode_vehicles(v))
    for f in ("x", "y", "heading", "speed", "route"):
        np.testing.assert_allclose(getattr(out, f), getattr(v, f))
    np.testing.assert_allclose(out.length, v.length, rtol=1e-6)
    assert len(decode_vehicles(encode_vehicles(VehicleArrays.empty())).x) == 0
    msg = encode_vehicles(v)
    msg.fields = [f for f in msg.fields if f.name != "route"]
    with pytest.raises(MessageError, match="lacks fields"):
        decode_vehicles(msg)
    msg = encode_vehicles(v)
    msg.data = bytes(msg.data)[:10]
    with pytest.raises(MessageError, match="bytes for 2 points"):
        decode_vehicles(msg)
    msg = encode_vehicles(v)
    msg.fields[1].datatype = PointField.INT8
    with pytest.raises(MessageError, match="unsupported field type"):
        decode_vehicles(msg)


def test_lights_and_commands():
    lights = decode_lights(encode_lights({"ns": (2, 3.5), "ew": (0, math.nan), "right": (2, math.inf)}))
    assert lights == {"ns": "green", "ew": "red", "right": "green"}
    bad = encode_lights({"ns": (7, 1.0), "ew": (math.nan, 1.0)})
    assert decode_lights(bad) == {}  # unknown codes dropped: the tracker then treats the group as red
    seq = np.array([[0.1, -1.0], [0.05, -0.5], [0.0, 0.0]])
    msg = encode_command(seq)
    np.testing.assert_allclose(decode_command(msg), seq)
    assert msg.points[2].time_from_start.nanosec == 200_000_000
    msg.joint_names = ["steer", "accel"]
    with pytest.raises(MessageError, match="expected"):
        decode_command(msg)
