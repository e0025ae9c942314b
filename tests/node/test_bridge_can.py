"""The bridge's CAN side as on a car, with real rclpy and python-can ``virtual`` buses (no SocketCAN here):
a bus that cannot be opened, the heartbeat at its DBC period, error frames decoded into the bus state,
reopening after the bus goes away, and stamped ``/diagnostics`` at about 1 Hz while the ego is invalid."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time
import uuid

import can
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import MultiThreadedExecutor

from idc_bridge.can_interface import CanBusSettings, VehicleCanCodec, create_bus

from test_bridge_car_mode import _wait_for

pytestmark = pytest.mark.ros
CODEC = VehicleCanCodec()
CMD_ID = CODEC.db.get_message_by_name("CONTROL_CMD").frame_id
HB_ID = CODEC.db.get_message_by_name("HEARTBEAT").frame_id


def test_a_bus_that_cannot_be_opened_is_one_line_naming_interface_and_channel():
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "idc_bridge.bridge_node",
            "--ros-args",
            "-p",
            "mode:=car",
            "-p",
            "can.interface:=socketcan",
            "-p",
            "can.channel:=idc_nocan7",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ),
    )
    assert p.returncode == 1, (p.stdout, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith(
        "bridge: cannot start: CAN bus cannot be opened: interface 'socketcan' channel 'idc_nocan7': "
    ), lines[0]
    assert "Traceback" not in p.stderr + p.stdout


class Listener:
    """A second node on the bridge's virtual channel: records every frame, can put error frames on it."""

    def __init__(self, channel: str) -> None:
        self.bus = create_bus(CanBusSettings(interface="virtual", channel=channel))
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(timeout=0.05)
            if m is not None:
                self.frames.append(m)

    def stamps(self, frame_id: int, since: float = 0.0) -> list[float]:
        return [m.timestamp for m in list(self.frames) if m.arbitration_id == frame_id and m.timestamp >= since]

    def error_frame(self, error_class: int, data: bytes = bytes(8)) -> None:
        self.bus.send(can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, data=data))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()


class Rig:
    """A bridge (``mode``) alone on a virtual CAN channel: no car answers, so the ego estimate stays invalid."""

    def __init__(self, tmp_path, mode: str) -> None:
        from idc_bridge.bridge_node import BridgeNode

        os.environ["IDC_CACHE_DIR"] = str(tmp_path / "cache")
        self.channel = f"bcan_{uuid.uuid4().hex[:8]}"
        self.listener = Listener(self.channel)
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        ns = f"/bcan{uuid.uuid4().hex[:8]}"
        P = rclpy.parameter.Parameter
        self.bridge = BridgeNode(
            context=self.ctx,
            namespace=ns,
            parameter_overrides=[
                P("mode", value=mode),
                P("warm_up_s", value=1.0),
                P("frame_wait_s", value=1.0),
                P("can.interface", value="virtual"),
                P("can.channel", value=self.channel),
            ],
        )
        self.io = rclpy.create_node("io", context=self.ctx, namespace=ns)
        self.diags: list[tuple[int, dict[str, DiagnosticStatus]]] = []  # (stamp [ns], statuses by suffix)
        self.io.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.ex = MultiThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.bridge)
        self.ex.add_node(self.io)
        threading.Thread(target=self.ex.spin, daemon=True).start()

    def _on_diag(self, m: DiagnosticArray) -> None:
        by = {st.name.rsplit(": ", 1)[-1]: st for st in m.status if st.name.startswith("bridge: ")}
        if by:
            self.diags.append((m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, by))

    def latest(self, which: str) -> dict[str, str]:
        return {v.key: v.value for v in self.diags[-1][1][which].values} if self.diags else {}

    def level(self, which: str) -> int:
        return self.diags[-1][1][which].level[0] if self.diags else -1

    def close(self) -> None:
        self.ex.shutdown()
        self.bridge.destroy_node()
        self.io.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.listener.close()


def test_car_mode_heartbeat_diagnostics_bus_state_and_reopen(tmp_path):
    rig = Rig(tmp_path, "car")
    try:
        # /diagnostics at about 1 Hz, stamped with the node clock, while no car answers (ego invalid)
        n0 = len(rig.diags)
        t0 = time.monotonic()
        assert _wait_for(lambda: len(rig.diags) >= n0 + 3, 10.0), len(rig.diags)
        rate = (len(rig.diags) - n0) / (time.monotonic() - t0)
        assert 0.5 <= rate <= 2.0, rate
        stamp_ns, statuses = rig.diags[-1]
        assert abs(stamp_ns - rig.io.get_clock().now().nanoseconds) < 3e9, stamp_ns
        assert set(statuses) == {"bridge", "can", "fusion"}
        fusion = rig.latest("fusion")
        assert fusion["valid"] == "False" and rig.level("fusion") == DiagnosticStatus.WARN[0]
        assert fusion["VEHICLE_STATE.valid"] == "False" and "never received" in fusion["VEHICLE_STATE.reason"]
        can_kv = rig.latest("can")
        assert can_kv["bus_state"] == "ERROR_ACTIVE" and rig.level("can") == DiagnosticStatus.OK[0], can_kv
        assert int(can_kv["frames_tx"]) > 0 and can_kv["rx.bus_open"] == can_kv["tx.bus_open"] == "1"

        # the heartbeat at its DBC cycle time (100 ms), the command at gate_rate_hz (50 Hz), from frame stamps
        hb = rig.listener.stamps(HB_ID)
        cmd = rig.listener.stamps(CMD_ID)
        assert len(hb) >= 10 and len(cmd) >= 50, (len(hb), len(cmd))
        hb_period = statistics.median(b - a for a, b in zip(hb, hb[1:]))
        cmd_period = statistics.median(b - a for a, b in zip(cmd, cmd[1:]))
        assert hb_period == pytest.approx(CODEC.cycle_time_s("HEARTBEAT"), abs=0.02), hb_period
        assert cmd_period == pytest.approx(0.02, abs=0.008), cmd_period
        assert 3.5 <= len(cmd) / len(hb) <= 7.0, (len(cmd), len(hb))  # 5 commands per heartbeat

        # error frames: error passive (controller, TX passive), then bus-off, then restarted
        rig.listener.error_frame(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
        assert _wait_for(lambda: rig.latest("can").get("bus_state") == "ERROR_PASSIVE", 5.0), rig.latest("can")
        assert rig.level("can") == DiagnosticStatus.WARN[0]
        assert rig.latest("can")["error.controller.tx_passive"] == "1"
        rig.listener.error_frame(0x040)
        assert _wait_for(lambda: rig.latest("can").get("bus_state") == "BUS_OFF", 5.0), rig.latest("can")
        assert rig.level("can") == DiagnosticStatus.ERROR[0] and "bus-off" in rig.diags[-1][1]["can"].message
        rig.listener.error_frame(0x100)
        assert _wait_for(lambda: rig.latest("can").get("bus_state") == "ERROR_ACTIVE", 5.0), rig.latest("can")
        kv = rig.latest("can")
        assert kv["entered.BUS_OFF"] == "1" and kv["error_frames"] == "3" and kv["error.restarted"] == "1"

        # the bus goes away under both threads: each reopens it with backoff, and the frames go on
        rig.bridge.sender.bus.bus.shutdown()
        rig.bridge.receiver.bus.bus.shutdown()
        t_gone = time.time()
        assert _wait_for(
            lambda: (
                int(rig.latest("can").get("tx.bus_reopens", 0)) >= 1
                and int(rig.latest("can").get("rx.bus_reopens", 0)) >= 1
            ),
            10.0,
        ), rig.latest("can")
        assert int(rig.latest("can")["send_errors"]) >= 1
        assert _wait_for(lambda: len(rig.listener.stamps(HB_ID, since=t_gone + 0.5)) >= 5, 10.0)
        assert _wait_for(lambda: rig.latest("can").get("rx.bus_open") == "1", 5.0)
    finally:
        rig.close()


def test_simulation_mode_diagnostics_at_1hz_while_the_car_never_answers(tmp_path):
    rig = Rig(tmp_path, "simulation")
    try:
        assert _wait_for(lambda: len(rig.diags) >= 3, 15.0), len(rig.diags)
        stamp_ns, statuses = rig.diags[-1]
        assert set(statuses) == {"bridge", "can", "fusion"}
        assert stamp_ns == 0  # the simulation's clock: the loop never got past its first step
        assert rig.latest("fusion")["valid"] == "False"
        assert rig.level("bridge") == DiagnosticStatus.WARN[0]
        # the first heartbeat went out (the car would answer it); no car: no frames came back
        assert rig.listener.stamps(HB_ID) and rig.latest("can")["accepted"] == "0"
    finally:
        rig.close()
