"""The loopback CAN hub through python-can's own socketcand client: who gets which frame, bad input."""

import socket
import time

import can
import pytest

from idc_bridge.can_hub import CanHub, frame_text, parse_send


@pytest.fixture
def hub():
    with CanHub() as h:
        yield h


def _bus(hub, channel="vcan_test"):
    return can.Bus(interface="socketcand", channel=channel, **hub.client_config())


def _wait_active(hub, n, channel=None):
    deadline = time.monotonic() + 5.0
    while hub.active_clients(channel) < n:
        assert time.monotonic() < deadline, "clients did not join"
        time.sleep(0.01)


def test_frames_reach_every_other_client_on_the_channel_not_the_sender(hub):
    a, b, c, other = _bus(hub), _bus(hub), _bus(hub), _bus(hub, "vcan_other")
    try:
        _wait_active(hub, 4)
        sent = [
            can.Message(arbitration_id=0x123, data=bytes([i, 0x0A, 0xFF, 0]), is_extended_id=False) for i in range(3)
        ]
        sent.append(
            can.Message(arbitration_id=0x18FF1234, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=True)
        )
        for m in sent:
            a.send(m)
        for rx in (b, c):
            got = [rx.recv(2.0) for _ in sent]
            assert [(g.arbitration_id, g.is_extended_id, bytes(g.data)) for g in got] == [
                (m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent
            ]  # in order, all bytes
        assert a.recv(0.2) is None and other.recv(0.2) is None
        assert hub.stats.frames == 4 and hub.stats.deliveries == 8
    finally:
        for bus in (a, b, c, other):
            bus.shutdown()


def test_a_bad_command_is_refused_and_counted_and_the_bus_goes_on(hub):
    rx = _bus(hub)
    raw = socket.create_connection((hub.host, hub.port))
    try:
        assert raw.recv(64) == b"< hi >"
        raw.sendall(b"< open vcan_test >")
        assert raw.recv(64) == b"< ok >"
        raw.sendall(b"< rawmode >")
        assert raw.recv(64) == b"< ok >"
        _wait_active(hub, 2)
        raw.sendall(b"< send 123 3 1 2 >< send xyz 1 0 >< send 7FF 2 a b >")
        got = rx.recv(2.0)
        assert got.arbitration_id == 0x7FF and bytes(got.data) == b"\x0a\x0b"
        assert hub.stats.refused == 2 and hub.stats.frames == 1
    finally:
        raw.close()
        rx.shutdown()


def test_hub_refuses_a_host_off_loopback():
    with pytest.raises(ValueError, match="loopback"):
        CanHub(host="0.0.0.0")


def test_protocol_lines():
    assert parse_send("< send 1A2 3 0 ff 1 >") == ("1A2", b"\x00\xff\x01")
    assert frame_text("1A2", b"\x00\xff\x01", 12.5) == "< frame 1A2 12.500000 00FF01 >"
    for bad in ("< send 123 2 1 >", "< sent 123 1 0 >", "< send 12 1 0 >", "< send 123 1 zz >"):
        with pytest.raises(ValueError):
            parse_send(bad)


def test_hub_clients_answers_from_another_connection(hub):
    from idc_bridge.can_hub import hub_clients

    assert hub_clients(hub.host, hub.port, "vcan_test") == 0
    a, b = _bus(hub), _bus(hub, "vcan_other")
    try:
        _wait_active(hub, 2)
        assert hub_clients(hub.host, hub.port, "vcan_test") == 1 and hub_clients(hub.host, hub.port, "vcan_other") == 1
        assert hub.active_clients() == 2  # the queries are no clients
    finally:
        a.shutdown()
        b.shutdown()
