"""CAN interface: DBC round trips, E2E checks, validity and timeouts, supervised receiver and sender.

Buses are real python-can ``virtual`` buses, one unique channel per test (no mocks).
"""

from __future__ import annotations

import math
import time
import uuid

import can
import cantools
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from idc_bridge.can_interface import (
    CanBusSettings,
    CanConfigError,
    CanEncodeError,
    CanMapping,
    CanReceiver,
    CanSender,
    FrameTracker,
    MessageValidity,
    PeriodicJob,
    VehicleCanCodec,
    create_bus,
    crc8_j1850,
    sum_xor,
)
from idc_planning.settings import SettingsError, from_mapping, load_yaml, node_parameters


@pytest.fixture(scope="module")
def codec():
    return VehicleCanCodec()


def channel() -> CanBusSettings:
    return CanBusSettings(
        interface="virtual",
        channel=f"test-{uuid.uuid4().hex}",
        receive_timeout_s=0.01,
        reopen_backoff_s=0.02,
        reopen_backoff_max_s=0.1,
    )


def wait_for(cond, timeout=3.0, step=0.01):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(step)
    return cond()


# ------------------------------------------------------------------------------------------------ DBC


def test_dbc_messages_ids_periods(codec):
    db = cantools.database.load_file(str(codec.dbc_path), strict=True)
    got = {m.name: (m.frame_id, m.length, m.cycle_time) for m in db.messages}
    assert got == {
        "CONTROL_CMD": (0x100, 8, 20),
        "HEARTBEAT": (0x101, 8, 100),
        "VEHICLE_STATE": (0x200, 8, 20),
        "VEHICLE_STATUS": (0x201, 8, 50),
        "RTK_LATITUDE": (0x300, 8, 50),
        "RTK_LONGITUDE": (0x302, 8, 50),
        "RTK_HEADING": (0x301, 8, 50),
    }
    assert codec.vehicle_messages == ("VEHICLE_STATE", "VEHICLE_STATUS", "RTK_LATITUDE", "RTK_LONGITUDE", "RTK_HEADING")
    assert codec.command_messages == ("CONTROL_CMD", "HEARTBEAT")
    assert codec.cycle_time_s("VEHICLE_STATE") == pytest.approx(0.02)
    # every frame that carries state or commands has an 8-bit counter and a checksum
    for m in db.messages:
        e2e = codec._e2e[m.name]
        assert e2e.counter and e2e.checksum and codec.counter_modulus(m.name) == 256, m.name


def test_checksum_algorithms():
    assert crc8_j1850(b"123456789") == 0x4B  # CRC-8/SAE-J1850 check value
    # with the CAN id as data ID (AUTOSAR E2E profile 1 style): the id's low and high bytes come first
    assert crc8_j1850(b"123", 0x1234) == crc8_j1850(bytes([0x34, 0x12]) + b"123") != crc8_j1850(b"123")
    assert sum_xor(bytes([1, 2, 3])) == 6 ^ 0xFF
    assert sum_xor(bytes([0xFF, 0x02])) == 0x01 ^ 0xFF


def test_frame_copied_onto_another_id_fails_its_checksum(codec):
    frame = codec.encode("VEHICLE_STATE", {"speed": 5.0, "yaw_rate": 0.0, "steering_wheel_angle": 0.0})
    assert codec.decode(frame).ok
    moved = can.Message(arbitration_id=0x201, data=bytes(frame.data), is_extended_id=False)  # VEHICLE_STATUS
    assert codec.decode(moved).kind == "checksum"
    plain = VehicleCanCodec(CanMapping(checksum_algorithm="crc8_j1850"))  # payload-only CRC cannot tell
    moved_plain = plain.encode("VEHICLE_STATE", {"speed": 5.0, "yaw_rate": 0.0, "steering_wheel_angle": 0.0})
    assert plain.decode(can.Message(arbitration_id=0x300, data=bytes(moved_plain.data), is_extended_id=False)).ok


def _res(codec, q):
    """Resolution of a quantity in SI (one DBC step)."""
    r = codec.refs[q]
    return abs(codec.db.get_message_by_name(r.message).get_signal_by_name(r.signal).scale) * codec._factor(q)


ROUND_TRIPS = {
    "VEHICLE_STATE": {
        "speed": st.floats(-27.0, 83.0),
        "yaw_rate": st.floats(-5.2, 5.2),
        "steering_wheel_angle": st.floats(-17.0, 17.0),
    },
    "RTK_LATITUDE": {"latitude": st.floats(-89.9, 89.9)},
    "RTK_LONGITUDE": {"longitude": st.floats(-179.9, 179.9)},
    "VEHICLE_STATUS": {"driver_engage": st.sampled_from([0.0, 1.0]), "vehicle_ready": st.sampled_from([0.0, 1.0])},
    "RTK_HEADING": {
        "heading": st.floats(0.0, 359.98),
        "altitude": st.floats(-499.0, 6000.0),
        "fix_quality": st.sampled_from([0.0, 1.0, 2.0, 4.0, 5.0]),
    },
    "CONTROL_CMD": {
        "cmd_front_wheel_angle": st.floats(-0.79, 0.79),
        "cmd_acceleration": st.floats(-9.9, 9.9),
        "cmd_enable": st.sampled_from([0.0, 1.0]),
        "cmd_brake_request": st.sampled_from([0.0, 1.0]),
    },
    "HEARTBEAT": {"heartbeat_state": st.sampled_from([0.0, 1.0, 2.0, 3.0])},
}


@pytest.mark.parametrize("message", sorted(ROUND_TRIPS))
def test_round_trip_every_message(codec, message):
    @hsettings(max_examples=40, deadline=None)
    @given(st.fixed_dictionaries(ROUND_TRIPS[message]))
    def check(values):
        frame = codec.encode(message, values)
        res = codec.decode(frame)
        assert res.ok, res.error
        assert res.message == message
        for q, v in values.items():
            assert res.quantities[q] == pytest.approx(v, abs=0.5 * _res(codec, q) + 1e-9), q

    check()


def test_counter_rolls_and_clipping():
    c = VehicleCanCodec()
    counters = [c.decode(c.encode_control(0.0, 0.0, True)).counter for _ in range(300)]
    assert counters == [i % 256 for i in range(300)]
    res = c.decode(c.encode_control(5.0, -100.0, True))  # clipped to the DBC range, not an exception
    assert res.ok and res.quantities["cmd_front_wheel_angle"] == pytest.approx(0.8)
    assert res.quantities["cmd_acceleration"] == pytest.approx(-10.0)
    with pytest.raises(CanEncodeError):
        c.encode_control(math.nan, 0.0, True)
    with pytest.raises(CanEncodeError):
        c.encode("VEHICLE_STATE", {"latitude": 1.0})


# ------------------------------------------------------------------------------------ bad frames


def _vs(codec, **kw):
    return codec.encode(
        "VEHICLE_STATE",
        {"speed": kw.get("speed", 5.0), "yaw_rate": 0.1, "steering_wheel_angle": 0.2},
        counter=kw.get("counter"),
    )


def test_bad_checksum_invalidates_until_next_good_frame():
    c = VehicleCanCodec()
    tr = FrameTracker(c, c.vehicle_messages)
    tr.handle(_vs(c, speed=5.0), 0.0)
    bad = _vs(c, speed=9.0)
    bad.data[0] ^= 0x01  # a bit flip in the speed
    res = tr.handle(bad, 0.01)
    assert res.kind == "checksum"
    snap = tr.snapshot(0.015)
    assert not snap.validity["VEHICLE_STATE"].valid
    assert "checksum" in snap.validity["VEHICLE_STATE"].reason
    assert snap.quantities["speed"] == pytest.approx(5.0)  # the bad frame did not update the value
    tr.handle(_vs(c, speed=6.0), 0.02)
    snap = tr.snapshot(0.025)
    assert snap.validity["VEHICLE_STATE"].valid and snap.quantities["speed"] == pytest.approx(6.0, abs=0.01)
    assert snap.stats["VEHICLE_STATE.checksum"] == 1


def test_counter_repeat_and_jump():
    c = VehicleCanCodec()
    tr = FrameTracker(c, c.vehicle_messages)
    tr.handle(_vs(c, counter=3), 0.0)
    tr.handle(_vs(c, counter=3), 0.01)
    st_ = tr.snapshot(0.01).validity["VEHICLE_STATE"]
    assert not st_.valid and "counter repeated" in st_.reason
    tr.handle(_vs(c, counter=5), 0.02)  # 3 -> 5: one lost frame is tolerated (max_counter_delta = 2)
    assert tr.snapshot(0.02).validity["VEHICLE_STATE"].valid
    tr.handle(_vs(c, counter=11), 0.03)
    st_ = tr.snapshot(0.03).validity["VEHICLE_STATE"]
    assert not st_.valid and "counter jumped 5 -> 11" in st_.reason
    tr.handle(_vs(c, counter=12), 0.04)  # re-synchronised on the jumped counter
    assert tr.snapshot(0.04).validity["VEHICLE_STATE"].valid
    for n in range(13, 256):
        tr.handle(_vs(c, counter=n), 0.05)
    tr.handle(_vs(c, counter=0), 0.06)  # wrap 255 -> 0 is continuous
    assert tr.snapshot(0.06).validity["VEHICLE_STATE"].valid
    assert tr.snapshot(0.06).stats["VEHICLE_STATE.counter_jumped"] == 1


def test_replayed_frames_are_refused_and_never_resynchronise():
    c = VehicleCanCodec()
    tr = FrameTracker(c, c.vehicle_messages)
    recorded = []
    for k in range(40):  # 0.8 s of VEHICLE_STATE at 50 Hz, the attacker records all of it
        f = _vs(c, speed=1.0 + 0.1 * k)
        recorded.append(f)
        assert tr.handle(f, 0.02 * k).ok
    assert tr.snapshot(0.8).validity["VEHICLE_STATE"].valid
    # replaying the frame from 16 frames ago (it passed a 4-bit counter) and then the whole recording
    for t, f in enumerate([recorded[-16]] + recorded, start=1):
        tr.handle(f, 0.78 + 0.0001 * t)
    snap = tr.snapshot(0.79)
    assert not snap.validity["VEHICLE_STATE"].valid and "a replayed frame?" in snap.validity["VEHICLE_STATE"].reason
    assert snap.quantities["speed"] == pytest.approx(1.0 + 0.1 * 39, abs=0.01)  # no replayed value was used
    assert snap.stats["VEHICLE_STATE.counter_went_back"] == 40 and snap.stats["VEHICLE_STATE.counter_repeated"] == 1
    tr.handle(_vs(c, speed=9.0), 0.80)  # the genuine sender's next frame is accepted: it was never re-synchronised
    assert tr.snapshot(0.80).validity["VEHICLE_STATE"].valid
    # after a timeout the next frame re-synchronises, whatever its counter, and is refused itself
    tr.handle(_vs(c, counter=7), 2.0)
    assert not tr.snapshot(2.0).validity["VEHICLE_STATE"].valid
    tr.handle(_vs(c, counter=8), 2.02)
    assert tr.snapshot(2.02).validity["VEHICLE_STATE"].valid


def test_malformed_frames_are_counted_never_raised(codec):
    c = VehicleCanCodec()
    tr = FrameTracker(c, c.vehicle_messages)
    good = _vs(c)
    lat = bytearray([0xFF, 0xFF, 0xFF, 0x7F, 0, 0, 0, 0])  # latitude 214.7 deg, counter 0, a valid checksum
    lat[7] = c._checksum(lat, 7, 0x300)
    cases = {
        "dlc": can.Message(arbitration_id=0x200, data=bytes(good.data[:5]), is_extended_id=False),
        "unknown_id": can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False),
        "unknown_id_ext": can.Message(arbitration_id=0x200, data=bytes(good.data), is_extended_id=True),
        "garbage": can.Message(
            arbitration_id=0x200, data=bytes([0xDE, 0xAD, 0xBE, 0xEF, 1, 2, 3, 4]), is_extended_id=False
        ),
        "range": can.Message(arbitration_id=0x300, data=bytes(lat), is_extended_id=False),
        "empty": can.Message(arbitration_id=0x301, data=b"", is_extended_id=False),
        "error": can.Message(arbitration_id=0x200, is_error_frame=True, is_extended_id=False),
        "remote": can.Message(arbitration_id=0x200, is_remote_frame=True, dlc=8, is_extended_id=False),
    }
    kinds = {name: tr.handle(frame, 0.0).kind for name, frame in cases.items()}
    assert kinds == {
        "dlc": "dlc",
        "unknown_id": "unknown_id",
        "unknown_id_ext": "unknown_id",
        "garbage": "checksum",
        "range": "range",
        "empty": "dlc",
        "error": "error_frame",
        "remote": "malformed",
    }
    snap = tr.snapshot(0.0)
    for msg in ("VEHICLE_STATE", "RTK_LATITUDE", "RTK_HEADING"):
        assert not snap.validity[msg].valid
    assert "checksum" in snap.validity["VEHICLE_STATE"].reason  # the latest bad frame: the garbage
    assert snap.stats["VEHICLE_STATE.dlc"] == 1 and snap.stats["VEHICLE_STATE.checksum"] == 1
    assert "outside" in snap.validity["RTK_LATITUDE"].reason
    assert "DLC 0" in snap.validity["RTK_HEADING"].reason
    assert snap.stats["unknown_id"] == 2 and snap.stats["malformed"] == 1 and snap.stats["error_frames"] == 1
    assert snap.quantities == {}
    # frames of known messages this tracker does not track (our own commands) are ignored, not errors
    assert tr.handle(c.encode_control(0.0, 0.0, True), 0.0) is None
    assert tr.snapshot(0.0).stats["ignored"] == 1


def test_timeout_relative_to_period():
    c = VehicleCanCodec(CanMapping(timeout_factor=3.0))
    tr = FrameTracker(c, c.vehicle_messages)
    assert tr.snapshot(0.0).validity["VEHICLE_STATE"].reason == "VEHICLE_STATE: never received"
    tr.handle(_vs(c), 10.0)
    tr.handle(c.encode("RTK_LATITUDE", {"latitude": 31.0}), 10.0)
    s = tr.snapshot(10.055)  # VEHICLE_STATE limit 3 x 20 ms, RTK 3 x 50 ms
    assert s.validity["VEHICLE_STATE"].valid and s.validity["RTK_LATITUDE"].valid
    s = tr.snapshot(10.065)
    assert not s.validity["VEHICLE_STATE"].valid and "timeout" in s.validity["VEHICLE_STATE"].reason
    assert s.validity["RTK_LATITUDE"].valid
    assert s.status_of("speed").valid is False and s.status_of("latitude").valid
    assert not tr.snapshot(10.16).validity["RTK_LATITUDE"].valid


def test_message_validity_direct():
    v = MessageValidity("X", 0.1, 5.0)
    assert not v.status(0.0).valid and math.isinf(v.status(0.0).age_s)


# ------------------------------------------------------------------------------------------ mapping


USER_DBC = """VERSION ""
NS_ :
BS_:
BU_: GW PC
BO_ 1024 ESP_STATUS: 8 GW
 SG_ VehSpd : 0|16@1+ (0.01,0) [0|100] "m/s" PC
 SG_ YawRt : 16|16@1- (0.001,0) [-3|3] "rad/s" PC
 SG_ SWA : 32|16@1- (0.1,0) [-900|900] "deg" PC
 SG_ Alive : 48|4@1+ (1,0) [0|15] "" PC
 SG_ Crc : 56|8@1+ (1,0) [0|255] "" PC
BO_ 1040 GNSS_POS: 8 GW
 SG_ Lat : 0|32@1- (1E-007,0) [-90|90] "deg" PC
 SG_ Lon : 32|32@1- (1E-007,0) [-180|180] "deg" PC
BO_ 1041 GNSS_HDG: 8 GW
 SG_ Hdg : 0|16@1+ (0.01,0) [0|359.99] "deg" PC
BO_ 512 DBW_CMD: 8 PC
 SG_ SteerReq : 0|16@1- (0.1,0) [-900|900] "deg" GW
 SG_ AccReq : 16|16@1- (0.001,0) [-10|10] "m/s^2" GW
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 1024 10;
"""


def test_user_dbc_mapped_by_names(tmp_path):
    path = tmp_path / "car.dbc"
    path.write_text(USER_DBC)
    m = from_mapping(
        CanMapping,
        {
            "dbc_file": str(path),
            "speed": "ESP_STATUS.VehSpd",
            "yaw_rate": "ESP_STATUS.YawRt",
            "steering_wheel_angle": "ESP_STATUS.SWA",
            "latitude": "GNSS_POS.Lat",
            "longitude": "GNSS_POS.Lon",
            "altitude": "",
            "heading": "GNSS_HDG.Hdg",
            "fix_quality": "",
            "driver_engage": "",
            "vehicle_ready": "",
            "cmd_front_wheel_angle": "DBW_CMD.SteerReq",
            "cmd_acceleration": "DBW_CMD.AccReq",
            "cmd_enable": "",
            "cmd_brake_request": "",
            "heartbeat_state": "",
            "counters": ["ESP_STATUS.Alive"],
            "checksums": ["ESP_STATUS.Crc"],
            "checksum_algorithm": "sum_xor",
            "speed_unit": "m/s",
            "yaw_rate_unit": "rad/s",
            "cmd_angle_unit": "deg",
            "cmd_angle_is_steering_wheel": True,
            "steering_ratio": 16.0,
        },
    )
    c = VehicleCanCodec(m)
    assert c.cycle_time_s("ESP_STATUS") == pytest.approx(0.01)
    assert c.cycle_time_s("GNSS_POS") == pytest.approx(m.default_cycle_time_s)
    res = c.decode(c.encode("ESP_STATUS", {"speed": 12.34, "yaw_rate": -0.2, "steering_wheel_angle": 1.0}))
    assert res.ok and res.quantities["speed"] == pytest.approx(12.34)
    assert res.quantities["steering_wheel_angle"] == pytest.approx(1.0, abs=1e-3)
    cmd = c.decode(c.encode_control(0.1, 0.5, True))  # front-wheel 0.1 rad -> steering-wheel 91.7 deg request
    assert cmd.signals["SteerReq"] == pytest.approx(math.degrees(1.6), abs=0.05)
    assert cmd.quantities["cmd_front_wheel_angle"] == pytest.approx(0.1, abs=1e-4)


def test_mapping_errors(tmp_path):
    with pytest.raises(CanConfigError, match="speed: signal 'Nope'"):
        VehicleCanCodec(CanMapping(speed="VEHICLE_STATE.Nope"))
    with pytest.raises(CanConfigError, match="message 'NOPE'"):
        VehicleCanCodec(CanMapping(heading="NOPE.Heading"))
    with pytest.raises(CanConfigError, match="required"):
        VehicleCanCodec(CanMapping(speed=""))
    with pytest.raises(CanConfigError, match="8-bit byte-aligned"):
        VehicleCanCodec(CanMapping(checksums=("HEARTBEAT.State",)))
    with pytest.raises(SettingsError, match="checksum_algorithm"):
        from_mapping(CanMapping, {"checksum_algorithm": "md5"})
    (tmp_path / "bad.dbc").write_text("this is not a dbc")
    with pytest.raises(CanConfigError, match="cannot load"):
        VehicleCanCodec(CanMapping(dbc_file=str(tmp_path / "bad.dbc")))


def test_bridge_yaml_builds_every_settings(repo_root):
    from idc_bridge.command_gate import GateSettings
    from idc_bridge.fusion import FusionSettings
    from idc_bridge.vehicle_sim import SimSettings

    doc = load_yaml(repo_root / "config" / "bridge.yaml")
    assert list(doc) == ["/**"]  # applies to the bridge under any name space
    p = node_parameters(doc, "bridge")
    src = "config/bridge.yaml"
    assert p["mode"] == "car" and p["engage_at_start"] is False
    assert from_mapping(CanBusSettings, p["can"], source=src).interface == "socketcan"
    mapping = from_mapping(CanMapping, p["mapping"], source=src)
    assert mapping == CanMapping()
    assert from_mapping(FusionSettings, p["fusion"], source=src) == FusionSettings()
    assert from_mapping(GateSettings, p["gate"], source=src) == GateSettings()
    sim_doc = load_yaml(repo_root / "config" / "vehicle_sim.yaml")
    assert list(sim_doc) == ["/**"]
    s = node_parameters(sim_doc, "vehicle_sim")
    assert from_mapping(CanBusSettings, s["can"], source=src).interface == "virtual"
    assert from_mapping(SimSettings, s["sim"], source=src) == SimSettings()
    VehicleCanCodec(mapping)


# ------------------------------------------------------------------------------ receiver / sender


def test_receiver_decodes_and_survives_closed_bus():
    bs = channel()
    c = VehicleCanCodec()
    tx = create_bus(bs)
    try:
        with CanReceiver(bs, c) as rx:
            assert wait_for(lambda: rx.bus.bus is not None)
            tx.send(_vs(c, speed=7.0))
            tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x200, data=b"\x01\x02", is_extended_id=False))
            assert wait_for(lambda: rx.snapshot().stats.get("frames", 0) >= 3)
            s = rx.snapshot()
            assert s.quantities["speed"] == pytest.approx(7.0, abs=0.01)
            assert s.stats["unknown_id"] == 1 and s.stats["VEHICLE_STATE.dlc"] == 1
            assert not s.validity["VEHICLE_STATE"].valid  # the latest frame was bad
            # the bus dies under the receiver: it reopens and goes on
            rx.bus.bus.shutdown()
            assert wait_for(lambda: rx.snapshot().stats["bus_reopens"] >= 1)
            assert rx.running and rx.snapshot().stats["bus_errors"] >= 1
            tx.send(_vs(c, speed=8.0))
            assert wait_for(lambda: rx.snapshot().quantities["speed"] == pytest.approx(8.0, abs=0.01))
            assert rx.snapshot().validity["VEHICLE_STATE"].valid
        assert not rx.running
    finally:
        tx.shutdown()


def test_receiver_retries_failing_open_with_backoff():
    bs = channel()
    c = VehicleCanCodec()
    attempts = []

    def flaky(settings):
        attempts.append(time.monotonic())
        if len(attempts) <= 3:
            raise (OSError if len(attempts) % 2 else can.CanInitializationError)("no such device")
        return create_bus(settings)

    tx = create_bus(bs)
    try:
        with CanReceiver(bs, c, bus_factory=flaky) as rx:
            assert wait_for(lambda: rx.bus.bus is not None)
            assert len(attempts) == 4 and rx.snapshot().stats["bus_errors"] == 3
            gaps = [b - a for a, b in zip(attempts, attempts[1:])]
            assert gaps[0] >= 0.015 and gaps[2] >= gaps[0]  # exponential backoff 0.02, 0.04, 0.08
            tx.send(_vs(c, speed=3.0))
            assert wait_for(lambda: "speed" in rx.snapshot().quantities)
    finally:
        tx.shutdown()


def test_sender_periodic_and_survives_producer_errors():
    bs = channel()
    c = VehicleCanCodec()
    calls = {"n": 0}

    def flaky_heartbeat(now):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("producer bug")
        return [c.encode_heartbeat(2)]

    rx_bus = create_bus(bs)
    sender = CanSender(
        bs,
        [
            PeriodicJob("cmd", 0.02, lambda now: [c.encode_control(0.0, 0.5, True)]),
            PeriodicJob("hb", 0.1, flaky_heartbeat),
        ],
    )
    try:
        with sender:
            t_end = time.monotonic() + 0.5
            got = []
            while time.monotonic() < t_end:
                m = rx_bus.recv(timeout=0.05)
                if m is not None:
                    got.append(m.arbitration_id)
        n_cmd, n_hb = got.count(0x100), got.count(0x101)
        assert 15 <= n_cmd <= 30, n_cmd  # 25 expected in 0.5 s
        assert 3 <= n_hb <= 6, n_hb
        assert sender.stats["producer_errors"] == 1
    finally:
        rx_bus.shutdown()


# ------------------------------------------------------------------------- error frames, sender queue


def _error(cls: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=cls, is_error_frame=True, is_extended_id=False, data=data)


@pytest.mark.parametrize(
    "cls, data, kinds, state",
    [
        (0x040, bytes(8), ("bus_off",), "BUS_OFF"),
        (0x004, bytes([0, 0x10, 0, 0, 0, 0, 0, 0]), ("controller", "controller.rx_passive"), "ERROR_PASSIVE"),
        (0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0]), ("controller", "controller.tx_warning"), "ERROR_WARNING"),
        (0x004, bytes([0, 0x01, 0, 0, 0, 0, 0, 0]), ("controller", "controller.rx_overflow"), None),
        (0x200, bytes([0, 0, 0, 0, 0, 0, 130, 4]), ("error_counter",), "ERROR_PASSIVE"),
        (0x200, bytes([0, 0, 0, 0, 0, 0, 12, 100]), ("error_counter",), "ERROR_WARNING"),
        (0x200, bytes([0, 0, 0, 0, 0, 0, 3, 0]), ("error_counter",), "ERROR_ACTIVE"),
        (0x100, bytes(8), ("restarted",), "ERROR_ACTIVE"),
        (0x028, b"", ("protocol", "no_ack"), None),  # a short payload reads as zeros
    ],
)
def test_error_frames_decode_to_the_bus_state(cls, data, kinds, state):
    from idc_bridge.can_interface import decode_error_frame

    ef = decode_error_frame(_error(cls, data))
    assert ef.kinds == kinds and ef.state == state
    if cls == 0x200:
        assert (ef.tx_errors, ef.rx_errors) == (data[6], data[7])


def test_bus_state_follows_error_frames_and_reports_its_level():
    from idc_bridge.can_interface import ERROR, OK, WARN, can_report

    c = VehicleCanCodec()
    tr = FrameTracker(c, c.vehicle_messages)
    tx = {"sent": 5, "tx_bus_open": 1}
    assert tr.snapshot(0.0).bus_state == "ERROR_ACTIVE" and can_report(tr.snapshot(0.0), tx)[0] == OK
    tr.handle(_error(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0])), 0.0)
    level, message, kv = can_report(tr.snapshot(0.0), tx)
    assert (level, kv["bus_state"], kv["error.controller.tx_passive"]) == (WARN, "ERROR_PASSIVE", "1"), kv
    tr.handle(_error(0x040), 0.1)
    level, message, kv = can_report(tr.snapshot(0.1), tx)
    assert level == ERROR and "bus-off" in message and kv["entered.BUS_OFF"] == "1" and kv["frames_tx"] == "5"
    tr.handle(_error(0x100), 0.2)
    assert tr.snapshot(0.2).bus_state == "ERROR_ACTIVE"
    # python-can's own state, where an interface reports one: ERROR is bus-off
    tr.on_interface_state(can.BusState.ERROR)
    assert tr.snapshot(0.3).bus_state == "BUS_OFF"
    tr.on_interface_state(can.BusState.ACTIVE)
    assert tr.snapshot(0.3).bus_state == "ERROR_ACTIVE"
    # a tx bus that is down is an error whatever the state
    assert can_report(tr.snapshot(0.3), {"tx_bus_open": 0})[0] == ERROR
    # rejected frames are listed by message and reason
    tr.handle(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False), 0.4)
    assert can_report(tr.snapshot(0.4), tx)[2]["reject.VEHICLE_STATE.checksum"] == "1"


def test_open_failure_is_one_line_naming_interface_and_channel():
    from idc_bridge.can_interface import CanBusUnavailable, open_bus

    with pytest.raises(CanBusUnavailable) as err:
        open_bus(CanBusSettings(interface="socketcan", channel="idc_nocan3"))
    text = str(err.value)
    assert "\n" not in text and "interface 'socketcan' channel 'idc_nocan3'" in text and "ip link" in text
    with pytest.raises(CanBusUnavailable, match="interface 'nosuchinterface' channel 'x'"):
        open_bus(CanBusSettings(interface="nosuchinterface", channel="x"))


def test_sender_sends_submitted_frames_in_order_and_reopens_after_the_bus_goes_away():
    bs = channel()
    c = VehicleCanCodec()
    rx_bus = create_bus(bs)
    got: list[can.Message] = []

    def drain(until):
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and not until():
            m = rx_bus.recv(timeout=0.02)
            if m is not None:
                got.append(m)
        return until()

    sender = CanSender(bs).open()
    try:
        with sender:
            sender.submit([c.encode_control(0.0, float(i) * 0.1, True) for i in range(5)] + [None])
            assert drain(lambda: len(got) >= 5)
            assert [round(c.decode(m).quantities["cmd_acceleration"], 3) for m in got] == [0.0, 0.1, 0.2, 0.3, 0.4]
            sender.bus.bus.shutdown()  # the bus goes away under the thread
            sender.submit([c.encode_heartbeat(1)])  # fails on the closed bus
            assert wait_for(lambda: sender.bus.reopens >= 1)
            assert wait_for(lambda: sender.snapshot_stats()["send_errors"] >= 1)
            sender.submit([c.encode_heartbeat(2)])
            assert drain(lambda: any(m.arbitration_id == 0x101 for m in got))
        stats = sender.snapshot_stats()
        assert stats["tx_bus_reopens"] >= 1 and stats["sent.0x100"] == 5 and stats["submitted"] == 7
    finally:
        rx_bus.shutdown()
