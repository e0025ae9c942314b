"""The tracker benchmark's ROS floor: an ego-state message goes out, through a bare echo node in its own
process, and comes back (``python -m idc_control.bench`` reports its round trip)."""

import math

import pytest

from idc_control.bench import time_ros_echo

pytestmark = pytest.mark.ros


def test_echo_round_trip_is_measured_over_a_second_process():
    out = time_ros_echo(seconds=1.5, period=0.05)
    assert out["ros_echo_messages"] >= 10  # ~30 sent in the window: the echo process answered them
    assert 0.0 < out["ros_echo_round_trip_ms_p50"] <= out["ros_echo_round_trip_ms_p99"]
    assert math.isfinite(out["ros_echo_round_trip_ms_p99"])
