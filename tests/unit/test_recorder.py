"""Recording core: ROS 2 schemas for MCAP, the MCAP file read back by mcap + mcap-ros2-support, CAN logs."""

import time

import can
import numpy as np
import pytest

from idc_bridge.recorder import (
    CanLog,
    McapRecording,
    RecordingError,
    is_recorded,
    message_definition,
    qos_for,
    recording_files,
    resolve,
)


def test_message_definition_carries_every_nested_type_once():
    text = message_definition("nav_msgs/msg/Odometry")
    deps = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert set(deps) == {
        "std_msgs/Header",
        "builtin_interfaces/Time",
        "geometry_msgs/PoseWithCovariance",
        "geometry_msgs/Pose",
        "geometry_msgs/Point",
        "geometry_msgs/Quaternion",
        "geometry_msgs/TwistWithCovariance",
        "geometry_msgs/Twist",
        "geometry_msgs/Vector3",
    }
    assert len(deps) == len(set(deps)) and "string child_frame_id" in text
    # constants are no dependencies; arrays of a type in the same package are
    diag = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    assert "MSG: diagnostic_msgs/KeyValue" in diag and "MSG: diagnostic_msgs/DiagnosticStatus" in diag
    with pytest.raises(RecordingError, match="no_such_pkg"):
        message_definition("no_such_pkg/msg/Nothing")


def test_mcap_round_trip_decodes_with_mcap_ros2_and_the_stack_decoders(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages
    from rclpy.serialization import serialize_message

    from idc_control.msgs import decode_ego_state, decode_vehicles, encode_ego_state, encode_vehicles
    from idc_control.situation import VehicleArrays

    ego = np.array([1.5, -20.0, 4.0, 0.1, 1.2, 0.05])
    veh = VehicleArrays(
        np.array([1.0, 2.0]),
        np.array([3.0, 4.0]),
        np.array([0.0, 1.0]),
        np.array([5.0, 6.0]),
        np.array([0, 2]),
        np.array([4.5, 4.8]),
        np.array([1.8, 2.0]),
        ["a", "b"],
    )
    rec = McapRecording(tmp_path / "drive.mcap", {"task": "left"})
    rec.add("/ns/idc/ego_state", "nav_msgs/msg/Odometry", serialize_message(encode_ego_state(ego)), 10)
    rec.add("/ns/idc/surrounding_vehicles", "sensor_msgs/msg/PointCloud2", serialize_message(encode_vehicles(veh)), 20)
    rec.add("/ns/idc/ego_state", "nav_msgs/msg/Odometry", serialize_message(encode_ego_state(ego + 1)), 30)
    rec.close()
    rec.add("/ns/idc/ego_state", "nav_msgs/msg/Odometry", serialize_message(encode_ego_state(ego)))  # dropped
    assert rec.counts == {"/ns/idc/ego_state": 2, "/ns/idc/surrounding_vehicles": 1}
    msgs = list(read_ros2_messages(str(tmp_path / "drive.mcap")))
    assert [m.channel.topic for m in msgs] == ["/ns/idc/ego_state", "/ns/idc/surrounding_vehicles", "/ns/idc/ego_state"]
    assert [m.log_time_ns for m in msgs] == [10, 20, 30]
    np.testing.assert_allclose(decode_ego_state(msgs[0].ros_msg), ego, atol=1e-12)
    np.testing.assert_allclose(decode_ego_state(msgs[2].ros_msg), ego + 1, atol=1e-12)
    got = decode_vehicles(msgs[1].ros_msg)
    np.testing.assert_array_equal(got.x, veh.x)
    np.testing.assert_array_equal(got.route, veh.route)
    with open(tmp_path / "drive.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        assert {m.name: dict(m.metadata) for m in reader.iter_metadata()} == {"idc": {"task": "left"}}


def test_qos_follows_the_publishers():
    assert qos_for([]) == ("reliable", "volatile")
    assert qos_for([("reliable", "transient_local")]) == ("reliable", "transient_local")
    assert qos_for([("reliable", "transient_local"), ("reliable", "volatile")]) == ("reliable", "volatile")
    assert qos_for([("best_effort", "volatile"), ("reliable", "volatile")]) == ("best_effort", "volatile")


def test_which_topics_are_recorded():
    assert is_recorded("/car1/idc/ego_state", "/car1") and is_recorded("/idc/ego_state", "/")
    assert is_recorded("/diagnostics", "/car1") and is_recorded("/tf", "/")
    assert not is_recorded("/car2/idc/ego_state", "/car1") and not is_recorded("/rosout", "/")
    assert resolve("idc/ego_state", "/car1") == "/car1/idc/ego_state" and resolve("/clock", "/car1") == "/clock"
    assert resolve("idc/ego_state", "/") == "/idc/ego_state"


@pytest.mark.parametrize("suffix", ["blf", "asc"])
def test_can_log_holds_every_frame_of_the_bus(tmp_path, suffix):
    from idc_bridge.can_hub import CanHub

    with CanHub() as hub:
        # a channel name ending in a number too large for a BLF channel index: the log numbers its one bus 1
        log = CanLog(tmp_path / f"can.{suffix}", "socketcand", "vcan_log7000123", **hub.client_config())
        tx = can.Bus(interface="socketcand", channel="vcan_log7000123", **hub.client_config())
        deadline = time.monotonic() + 5.0
        while hub.active_clients() < 2:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        sent = [
            can.Message(arbitration_id=0x100 + i, data=bytes([i, 255 - i, 7]), is_extended_id=False) for i in range(20)
        ]
        for m in sent:
            tx.send(m)
        deadline = time.monotonic() + 5.0
        while log.frames < len(sent):
            assert time.monotonic() < deadline, log.frames
            time.sleep(0.01)
        log.close()
        log.close()  # once
        tx.shutdown()
    got = list(can.LogReader(str(tmp_path / f"can.{suffix}")))
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [(m.arbitration_id, bytes(m.data)) for m in sent]


def test_bad_can_log_or_recording_paths_say_what_is_wrong(tmp_path):
    with pytest.raises(RecordingError, match=r"suffix"):
        CanLog(tmp_path / "can.txt", "virtual", "x")
    with pytest.raises(RecordingError, match="cannot open 'no_such_interface'"):
        CanLog(tmp_path / "can.blf", "no_such_interface", "x")
    with pytest.raises(RecordingError, match="no recording"):
        recording_files(tmp_path)
    (tmp_path / "drive.mcap").write_bytes(b"")
    (tmp_path / "can.asc").write_text("")
    files = recording_files(tmp_path)
    assert files.mcap == tmp_path / "drive.mcap" and files.can_log == tmp_path / "can.asc"
