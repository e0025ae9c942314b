"""The lock-step loop's car and world in simulation mode (no ROS): the simulated car over CAN, SUMO with the
episode judge. :mod:`idc_bridge.lockstep` says what each does in a step."""

from __future__ import annotations

import threading
import time

import numpy as np

from idc_control.constraints import overlapping
from idc_control.outcome import EpisodeJudge, unavoidable_ahead, unavoidable_behind
from idc_control.situation import TaskContext

from .can_interface import FrameTracker, SupervisedBus, VehicleCanCodec, poll_interface_state
from .command_gate import GateOutput
from .fusion import EgoEstimate, EgoFusion
from .sumo_sim import SumoSim

ENTRY_CLEARANCE_M = 4.0  # SUMO vehicles with a circle closer than this to one of the entering ego's make room [m]


class CanCar:
    """:class:`~idc_bridge.lockstep.Car` on the CAN bus: frames out through ``submit`` (the send thread), the
    car's frames in from ``rx_bus``, fused into the ego state.

    Each step sends CONTROL_CMD, and HEARTBEAT whenever its DBC period of simulation time has passed."""

    def __init__(
        self,
        codec: VehicleCanCodec,
        submit,
        rx_bus: SupervisedBus,
        frames: FrameTracker,
        fusion: EgoFusion,
        heartbeat_period_s: float | None,
        frame_wait_s: float,
        receive_timeout_s: float,
        stop: threading.Event,
    ) -> None:
        self.codec, self.submit, self.rx_bus, self.frames, self.fusion = codec, submit, rx_bus, frames, fusion
        self.heartbeat_period_ns = None if heartbeat_period_s is None else int(round(heartbeat_period_s * 1e9))
        self.frame_wait_s, self.receive_timeout_s, self.stop = frame_wait_s, receive_timeout_s, stop
        self._hb_t_ns: int | None = None

    def send(self, t_ns: int, out: GateOutput | None) -> None:
        frames = [] if out is None else [self.codec.encode_control(out.delta, out.a, out.enable, out.brake_request)]
        period = self.heartbeat_period_ns
        if period is not None and (self._hb_t_ns is None or t_ns - self._hb_t_ns >= period):
            self._hb_t_ns = t_ns
            frames.append(self.codec.encode_heartbeat(out.state_code if out is not None else 1))
        self.submit(frames)

    def state(self, t_ns: int) -> EgoEstimate | None:
        t = t_ns * 1e-9
        if not self._await_frames(t):
            return None
        return self.fusion.update(self.frames.snapshot(t))

    def _await_frames(self, t: float) -> bool:
        """Feed the car's frames (stamped ``t`` [s]) until each vehicle message arrived once (at most
        ``frame_wait_s`` of wall time)."""
        missing = set(self.codec.vehicle_messages)
        ids = {self.codec.db.get_message_by_name(m).frame_id: m for m in missing}
        deadline = time.monotonic() + self.frame_wait_s
        while missing and time.monotonic() < deadline and not self.stop.is_set():
            bus = self.rx_bus.get()
            if bus is None:
                continue
            try:
                f = bus.recv(timeout=self.receive_timeout_s)
            except Exception as exc:  # noqa: BLE001 - CanError, OSError: reopened with backoff
                self.rx_bus.fail(exc, "recv")
                continue
            self.rx_bus.ok()
            if f is None:
                continue
            self.frames.handle(f, t)
            missing.discard(ids.get(f.arbitration_id))
        if self.rx_bus.bus is not None:
            poll_interface_state(self.rx_bus.bus, self.frames)
        return not missing


class SumoWorld:
    """:class:`~idc_bridge.lockstep.World` on SUMO, judged by the task's :class:`EpisodeJudge`."""

    def __init__(self, sim: SumoSim, ctx: TaskContext) -> None:
        self.sim, self.ctx, self.judge = sim, ctx, EpisodeJudge(ctx)

    def enter(self, ego: np.ndarray) -> None:
        """The ego enters where traffic is: SUMO vehicles it would overlap, hit even braking fully, or that
        could not stop behind it make room."""
        veh = self.sim.vehicles()
        clear = (
            set(overlapping(ego, veh.x, veh.y, veh.heading, ENTRY_CLEARANCE_M))
            | set(unavoidable_ahead(ego, veh, self.ctx))
            | set(unavoidable_behind(ego, veh, self.ctx))
        )
        self.sim.remove_vehicles([veh.ids[i] for i in sorted(clear)])
        self.sim.add_ego(ego[0], ego[1], ego[4], ego[2], self.ctx.route.code)
        self.sim.step()

    def step(self, ego_before: np.ndarray, ego_after: np.ndarray | None) -> str | None:
        red_before = self.judge.red_wall(ego_before, self.sim.light_states())
        if ego_after is not None:
            self.sim.move_ego(ego_after[0], ego_after[1], ego_after[4], ego_after[2])
        self.sim.step()
        return self.judge.judge(ego_before if ego_after is None else ego_after, self.sim.vehicles(), red_before)

    def events(self) -> int:
        return len(self.sim.events)
