"""ROS 2 node ``bridge``: ego state from CAN + RTK, traffic and lights from SUMO, commands back over CAN.

Start-up is fail-safe: ``mode`` has no default (without it the node refuses to start, before it opens any
bus); an unknown parameter is refused; every parameter is read at start-up only (later changes are refused);
simulation mode runs on the python-can ``virtual`` interface unless told otherwise and refuses a real bus
(only ``virtual`` or a socketcan ``vcan*`` channel).

Car mode (``mode: car``): wall clock. A receive thread decodes the car's CAN frames; every
``step_length_s`` the fused ego state is published, the ego moved in SUMO, SUMO stepped and its vehicles and
lights published (on the executor). A send thread of its own (:class:`CanSender`) runs the gate at
``gate_rate_hz`` of the steady clock, whatever the executor does: the latest new command goes through the gate
onto CAN, its header stamp checked against the node clock, and the node clock against the steady clock
(frozen or backwards: the gate stops); the HEARTBEAT goes out at its DBC cycle time (``GenMsgCycleTime``).
Both threads reopen a failed bus with exponential backoff; a bus that cannot be opened at start-up ends the
start with one line naming interface and channel. Nothing engages at start (``engage_at_start`` is ignored with a
warning): ``idc/engage`` (std_msgs/Bool) is only a request; the command path is enabled by the car's own
engage switch on the CAN bus (VEHICLE_STATUS, see :mod:`idc_bridge.engage`).

The engage state is published on ``idc/engage_state`` (std_msgs/String, JSON, latched, on every change):
``{"mode", "engaged", "state", "reason", "requested", "driver_engage", "vehicle_ready", "gate_state",
"gate_reason"}``, ``state`` one of ENGAGED, REQUESTED (waiting for the driver's switch), DISENGAGED,
UNAVAILABLE (no valid vehicle status frame). ``/diagnostics`` (1 Hz of the steady clock in both modes, stamped
with the node clock, in simulation with the step's time) carries three statuses: ``bridge: bridge`` (the
engage state, every refused CAN frame counted by message and reason (``can.<MESSAGE>.<reason>``), the rejected
RTK fixes (``fusion.rtk_jump``) and the gate's refusals (``gate.<reason>``: stale / future stamps, clock
faults, engage types)), ``bridge: can`` (frames, rejects by reason, error frames, bus state ERROR_ACTIVE /
ERROR_WARNING / ERROR_PASSIVE / BUS_OFF, opens and reopens of each bus; see
:func:`idc_bridge.can_interface.can_report`) and ``bridge: fusion`` (estimate valid or why not, the RTK fix
check, each message's validity).

Simulation mode (``mode: simulation``) runs in lock-step, faster than real time, and publishes ``/clock``
(the other nodes use ``use_sim_time``). One step of ``step_length_s``:

1. publish ``idc/ego_state`` (fused from the CAN frames of the car), ``idc/surrounding_vehicles`` and
   ``idc/traffic_lights`` (SUMO) stamped t, then, ``inputs_lead_s`` later, ``/clock`` = t;
2. wait (wall clock, ``command_wait_s``) for the tracker's ``idc/control_cmd`` stamped t;
3. pass it through the command gate onto the CAN bus (CONTROL_CMD, and HEARTBEAT when its DBC period of
   simulation time has passed), through the send thread;
4. the car (``vehicle_sim``) integrates one step per CONTROL_CMD frame and answers with its state and
   RTK frames; the bridge fuses them into the ego state at t + step;
5. move the ego in SUMO to that state, step SUMO, judge the step (collision, off road, red light,
   passed) and publish the episode status on ``idc/episode`` (std_msgs/String, JSON, latched; with
   ``command_latency_ms``: the wall time from each step's ``/clock`` tick to its command).

Without a command in time the gate's stale-command brake takes over; the loop never blocks forever.

Classes: :class:`CarBridgeNode` and :class:`SimBridgeNode`, one per mode, on :class:`BridgeBase` (parameters,
CAN codec and fusion, command gate, SUMO, publishers, ``/diagnostics``, engage state). The simulation's
episode is :class:`idc_bridge.lockstep.LockStepLoop` (no ROS), with the car and SUMO of
:mod:`idc_bridge.lockstep_io`. :func:`BridgeNode` reads ``mode`` and builds the node of that mode.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock as RosClock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Bool, String
from trajectory_msgs.msg import JointTrajectory

from idc_control.msgs import decode_command, encode_ego_state, encode_lights, encode_vehicles
from idc_control.situation import TaskContext
from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.ros_params import declare_settings, freeze_parameters, read_settings, refuse_unknown_parameters
from idc_planning.scenario import load_scenario
from idc_planning.settings import from_mapping
from idc_planning.qos import BridgeInputQos
from idc_planning.spin_node import qos_profile, run_node

from .can_interface import (
    CanBusSettings,
    CanBusUnavailable,
    CanMapping,
    CanReceiver,
    CanSender,
    FrameTracker,
    PeriodicJob,
    SupervisedBus,
    VehicleCanCodec,
    can_report,
)
from .command_gate import CommandGate, GateSettings, read_clock_pair
from .engage import EngageArbiter, car_engage_signal
from .fusion import EgoFusion, FusionSettings
from .lockstep import LockStepLoop, LockStepSettings
from .lockstep_io import CanCar, SumoWorld
from .sumo_sim import SumoSim

DIAGNOSTICS_PERIOD_S = 1.0  # /diagnostics period, steady clock [s]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# the bridge's state outputs: reliable with a history, so that a reader that lags a step behind (a recorder on a
# loaded host) still gets every step; the tracker's own subscriptions keep the latest only
STATE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
MATCH_TIMEOUT_S = 5.0  # simulation: how long the first step waits for its readers to be matched [s]
READERS_SETTLE_S = 0.3  # ... and how long their matched count must stay unchanged [s]


def _stamp(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


MODES = ("simulation", "car")
#: python-can interface and channel of each mode when the parameters leave them empty
BUS_BY_MODE = {"simulation": ("virtual", "idc_sim"), "car": ("socketcan", "can0")}


def bus_for_mode(settings: CanBusSettings, mode: str) -> CanBusSettings:
    """The bus settings with an empty interface / channel filled in by mode (simulation: ``virtual``).

    Raises:
        ValueError: simulation mode on a bus that may be real (anything but ``virtual`` or socketcan ``vcan*``).
    """
    interface, channel = BUS_BY_MODE[mode]
    s = dataclasses.replace(settings, interface=settings.interface or interface, channel=settings.channel or channel)
    if mode == "simulation" and not (
        s.interface == "virtual" or (s.interface in ("socketcan", "socketcand") and s.channel.startswith("vcan"))
    ):
        raise ValueError(
            f"parameter can.interface: simulation mode drives a simulated car, but {s.interface!r} "
            f"channel {s.channel!r} may be a real bus; use 'virtual' (the default) or a socketcan "
            "(or socketcand, e.g. idc_bridge.can_hub) vcan channel"
        )
    return s


def _declare_mode(node: Node) -> None:
    node.declare_parameter(
        "mode",
        Parameter.Type.STRING,
        ParameterDescriptor(
            description="required, no default: simulation (lock-step with vehicle_sim, publishes /clock) or car "
            "(wall clock, real CAN)",
            additional_constraints=f"one of {list(MODES)}",
            read_only=True,
        ),
    )


def _read_mode(node: Node) -> str:
    """The declared ``mode`` parameter, checked (raises ValueError naming the parameter)."""
    try:
        mode = node.get_parameter("mode").value
    except ParameterUninitializedException:
        raise ValueError(
            "parameter mode is required (no default): 'car' (the real car: CAN bus, wall clock, "
            "engaged only by the car's engage switch) or 'simulation' (lock-step with vehicle_sim "
            "on a virtual CAN bus)"
        ) from None
    if mode not in MODES:
        raise ValueError(f"parameter mode: expected 'simulation' or 'car', got {mode!r}")
    return mode


class BridgeBase(Node):
    """What both modes share: every parameter (each mode declares all, so one parameter file serves both), the
    CAN codec, frame tracker and ego fusion, the command gate, SUMO, the publishers and subscriptions, the
    engage state and ``/diagnostics``. A subclass sets ``MODE`` and fills in the hooks; it starts in
    :meth:`_start`."""

    MODE = ""

    def __init__(self, **kwargs) -> None:
        super().__init__("bridge", **kwargs)

        def d(name, value, descriptor):  # every parameter is read at start-up only
            descriptor.read_only = True
            self.declare_parameter(name, value, descriptor)

        lockstep = LockStepSettings()
        d("scenario_file", DEFAULT_SCENARIO, ParameterDescriptor(description="scenario YAML (path or name)"))
        d("task", "left", ParameterDescriptor(description="ego task (its route in SUMO)"))
        _declare_mode(self)
        d("gate_rate_hz", 50.0, ParameterDescriptor(description="car mode: command gate / CAN send rate [Hz]"))
        d("step_length_s", 0.1, ParameterDescriptor(description="simulation step [s]"))
        d("sumo_seed", 0, ParameterDescriptor(description="SUMO random seed"))
        d("sumo_backend", "libsumo", ParameterDescriptor(description="libsumo (in-process) or traci (sumo-gui)"))
        d("sumo_gui", False, ParameterDescriptor(description="watch in sumo-gui (traci backend)"))
        d("warm_up_s", 60.0, ParameterDescriptor(description="traffic warm-up before the ego enters [s]"))
        d("max_steps", lockstep.max_steps, ParameterDescriptor(description="episode limit [steps]"))
        d(
            "command_wait_s",
            lockstep.command_wait_s,
            ParameterDescriptor(description="wall time to wait for a command [s]"),
        )
        d(
            "inputs_lead_s",
            lockstep.inputs_lead_s,
            ParameterDescriptor(description="simulation: wall time from a step's inputs to its /clock tick [s]"),
        )
        d("frame_wait_s", 2.0, ParameterDescriptor(description="wall time to wait for the car's frames [s]"))
        d(
            "engage_at_start",
            False,
            ParameterDescriptor(
                description="simulation only: command gate engaged at start (ignored with a warning in car mode)"
            ),
        )
        declare_settings(self, CanBusSettings, "can.", defaults={"interface": "", "channel": ""})
        for prefix, cls in (
            ("mapping.", CanMapping),
            ("fusion.", FusionSettings),
            ("gate.", GateSettings),
            ("qos.", BridgeInputQos),
        ):
            declare_settings(self, cls, prefix)
        refuse_unknown_parameters(self)
        p = self._param
        self.mode = _read_mode(self)
        if self.mode != self.MODE:
            raise ValueError(f"parameter mode: {type(self).__name__} runs mode {self.MODE!r}, got {self.mode!r}")
        self.can_settings = bus_for_mode(read_settings(self, CanBusSettings, "can."), self.mode)
        mapping = read_settings(self, CanMapping, "mapping.")
        self._check_mapping(mapping)
        self.fusion_settings = read_settings(self, FusionSettings, "fusion.")
        self.gate = CommandGate(read_settings(self, GateSettings, "gate."))
        self.lockstep_settings = from_mapping(
            LockStepSettings,
            {k: p(k) for k in ("max_steps", "command_wait_s", "inputs_lead_s")},
            source="bridge parameters",
        )
        self.scenario = load_scenario(resolve_config(p("scenario_file")))
        self.ctx = TaskContext(self.scenario, p("task"))
        self.codec = VehicleCanCodec(mapping, resolve_config(mapping.dbc_file))
        self.fusion = EgoFusion(
            self.scenario.spec.geodetic_origin, mapping.steering_ratio, self.ctx.vehicle, self.fusion_settings
        )
        self.frames = FrameTracker(self.codec, self.codec.vehicle_messages)
        self.heartbeat_period_s = (
            self.codec.cycle_time_s(self.codec.refs["heartbeat_state"].message)
            if "heartbeat_state" in self.codec.refs
            else None
        )
        self._stop = threading.Event()
        self.receiver: CanReceiver | None = None
        self.rx_bus: SupervisedBus | None = None
        self.sender = self._open_buses()  # before SUMO starts: a bus that cannot be opened ends the start here
        self.sim = SumoSim(
            self.scenario,
            seed=p("sumo_seed"),
            backend=p("sumo_backend"),
            use_gui=p("sumo_gui"),
            step_length=p("step_length_s"),
        )
        self.dt_ns = int(round(p("step_length_s") * 1e9))
        self.arbiter = EngageArbiter()
        self._engage_msg: str | None = None
        self._bus_state = "ERROR_ACTIVE"

        self.pub_clock = self.create_publisher(Clock, "/clock", 10)
        self.pub_ego = self.create_publisher(Odometry, "idc/ego_state", STATE)
        self.pub_veh = self.create_publisher(PointCloud2, "idc/surrounding_vehicles", STATE)
        self.pub_lights = self.create_publisher(JointState, "idc/traffic_lights", STATE)
        self.pub_episode = self.create_publisher(String, "idc/episode", LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_engage = self.create_publisher(String, "idc/engage_state", LATCHED)
        qos = read_settings(self, BridgeInputQos, "qos.")
        self.create_subscription(JointTrajectory, "idc/control_cmd", self._on_cmd, qos_profile(qos.control_cmd))
        self.create_subscription(Bool, "idc/engage", self._on_engage, qos_profile(qos.engage))
        self.result: dict | None = None
        # /diagnostics at 1 Hz of the steady clock in both modes, whatever the ego estimate and the loop do
        self.create_timer(
            DIAGNOSTICS_PERIOD_S, self._publish_diagnostics, clock=RosClock(clock_type=ClockType.STEADY_TIME)
        )
        freeze_parameters(self)
        self._start()

    def _param(self, name: str):
        return self.get_parameter(name).value

    # ------------------------------------------------------------------ hooks of the modes

    def _check_mapping(self, mapping: CanMapping) -> None:
        """Refuse a CAN mapping this mode cannot run with (ValueError naming the parameter)."""

    def _open_buses(self) -> CanSender:
        """Open the CAN side, return the send thread (raises :class:`CanBusUnavailable` naming interface and
        channel). Every bus is reopened with backoff after a failure."""
        raise NotImplementedError

    def _start(self) -> None:
        """Start the mode's threads and timers (the last step of the node's construction)."""
        raise NotImplementedError

    def _command(self, stamp_ns: int, command: np.ndarray) -> None:
        """A decoded command (its first [delta, a]) stamped ``stamp_ns`` [ns], on the executor."""
        raise NotImplementedError

    def _engage_request(self, accepted: bool, value) -> None:
        """An ``idc/engage`` request, after the arbiter ``accepted`` (or refused) it."""

    def _engage_fields(self) -> dict:
        """The mode's part of the engage state (see the module doc)."""
        raise NotImplementedError

    def _diagnostics_source(self) -> tuple:
        """(stamp [ns], frame snapshot, ego estimate, gate output, whether the command came) for /diagnostics."""
        raise NotImplementedError

    # ------------------------------------------------------------------ engage state

    def engage_state(self) -> dict:
        """What ``idc/engage_state`` says now (see the module doc)."""
        out = self.gate.last
        return {
            "mode": self.mode,
            **self._engage_fields(),
            "gate_state": out.state if out else "INIT",
            "gate_reason": out.reason if out else "not started",
        }

    def _publish_engage_state(self, out) -> None:
        """Publish the engage state when it changed (the gate's reason counts only while it is stopping)."""
        state = self.engage_state()
        key = json.dumps({**state, "gate_reason": out.reason if out is not None and out.state == "STOPPING" else ""})
        if key != self._engage_msg:
            self._engage_msg = key
            self.pub_engage.publish(String(data=json.dumps(state)))
            self.get_logger().info(
                f"engage state: {state['state']} ({state['reason']}); gate {state['gate_state']}: "
                f"{state['gate_reason']}"
            )

    # ------------------------------------------------------------------ callbacks (cache only)

    def _on_cmd(self, msg: JointTrajectory) -> None:
        try:
            seq = decode_command(msg)
        except ValueError as exc:
            self.get_logger().error(f"command rejected: {exc}")
            return
        self._command(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, seq[0])

    def _on_engage(self, msg: Bool) -> None:
        """A request only: in car mode the car's engage switch decides (:class:`EngageArbiter`)."""
        accepted = self.arbiter.request(msg.data)
        if not accepted:
            self.get_logger().error(self.arbiter.last_refusal)
        self._engage_request(accepted, msg.data)

    # ------------------------------------------------------------------ diagnostics

    def _publish_diagnostics(self) -> None:
        """1 Hz (steady clock), both modes: the bridge, its CAN bus and the fusion on ``/diagnostics``."""
        try:
            self.pub_diag.publish(self.diagnostics())
        except Exception as exc:  # noqa: BLE001 - a report that fails must not end the node
            self.get_logger().error(f"diagnostics failed: {exc!r}", throttle_duration_sec=5.0)

    def diagnostics(self) -> DiagnosticArray:
        """Three statuses, stamped (car: node clock; simulation: the step's time): ``<node>: bridge`` (gate,
        engage, every refusal counted), ``<node>: can`` (:func:`can_report`) and ``<node>: fusion``."""
        t_ns, snap, est, out, got_cmd = self._diagnostics_source()
        name = self.get_name()
        valid = est is not None and est.valid
        bridge = DiagnosticStatus(name=f"{name}: bridge", hardware_id="idc")
        bridge.level = DiagnosticStatus.OK if valid and got_cmd else DiagnosticStatus.WARN
        bridge.message = (
            "ok"
            if valid and got_cmd
            else (
                "no ego estimate yet"
                if est is None
                else est.reason
                if not est.valid
                else "not engaged"
                if out is None or not out.enable
                else "no command in time"
            )
        )
        engage = self.engage_state()
        kv = {
            "gate": out.reason if out else "not started",
            "gate_state": out.state if out else "INIT",
            "ego_valid": str(valid),
            "sumo_events": str(len(self.sim.events)),
            "sim_time_s": f"{t_ns * 1e-9:.1f}",
            "engage_state": engage["state"],
            "engage_reason": engage["reason"],
        }
        kv.update(self.rejections())
        if est is not None and est.note:
            kv["fusion.note"] = est.note
        if self.gate.last_refusal:
            kv["gate.last_refusal"] = self.gate.last_refusal
        bridge.values = [KeyValue(key=k, value=v) for k, v in kv.items()]

        level, message, can_kv = can_report(snap, self.sender.snapshot_stats())
        if snap.bus_state != self._bus_state:
            self.get_logger().warning(
                f"CAN bus state {self._bus_state} -> {snap.bus_state} "
                f"({self.can_settings.interface} {self.can_settings.channel})"
            )
            self._bus_state = snap.bus_state
        can_st = DiagnosticStatus(
            name=f"{name}: can",
            hardware_id=f"{self.can_settings.interface}:{self.can_settings.channel}",
            level=bytes([level]),
            message=message,
            values=[KeyValue(key=k, value=v) for k, v in can_kv.items()],
        )

        fusion = DiagnosticStatus(name=f"{name}: fusion", hardware_id="idc")
        fusion.level = DiagnosticStatus.OK if valid else DiagnosticStatus.WARN
        fusion.message = "ok" if valid else ("no ego estimate yet" if est is None else est.reason)
        fkv = {
            "valid": str(valid),
            "rtk_rejected": str(self.fusion.rejected.get("rtk_jump", 0)),
            "last_rejection": self.fusion.last_rejection or "",
        }
        if est is not None:
            fkv["stamp_s"] = f"{est.stamp:.3f}"
            if valid:
                x, y, v, _, phi, _ = (float(q) for q in est.state)
                fkv.update(x_m=f"{x:.3f}", y_m=f"{y:.3f}", v_mps=f"{v:.3f}", heading_rad=f"{phi:.4f}")
        for msg_name, vs in sorted(snap.validity.items()):
            fkv[f"{msg_name}.valid"] = str(vs.valid)
            if not vs.valid:
                fkv[f"{msg_name}.reason"] = vs.reason
        fusion.values = [KeyValue(key=k, value=v) for k, v in fkv.items()]
        arr = DiagnosticArray(status=[bridge, can_st, fusion])
        arr.header.stamp = _stamp(t_ns)
        return arr

    def rejections(self) -> dict[str, str]:
        """Every refusal so far, counted by where and why: ``can.<MESSAGE>.<reason>`` and ``can.<kind>`` (frames),
        ``fusion.<reason>`` (RTK fixes), ``gate.<reason>`` (commands, clocks, engage values), ``engage.<reason>``."""
        snap = self.fusion.snapshot
        counts: dict[str, int] = {}
        if snap is not None:
            for k, n in snap.stats.items():
                if "." in k or k in ("unknown_id", "malformed", "internal_error"):
                    counts[f"can.{k}"] = n
        counts.update({f"fusion.{k}": n for k, n in self.fusion.rejected.items()})
        counts.update({f"gate.{k}": n for k, n in self.gate.refused.items()})
        counts.update({f"engage.{k}": n for k, n in self.arbiter.refused.items()})
        return {k: str(n) for k, n in sorted(counts.items())}

    def destroy_node(self) -> None:
        self._stop.set()
        self._stop_mode()
        self.sender.stop()
        if self.receiver is not None:
            self.receiver.stop()
        try:
            self.sim.close()
        finally:
            if self.rx_bus is not None:
                self.rx_bus.close()
        super().destroy_node()

    def _stop_mode(self) -> None:
        """End the mode's own threads (before the buses close)."""


class CarBridgeNode(BridgeBase):
    """``mode: car``, wall clock: a CAN receive thread; every ``step_length_s`` the fused ego state, SUMO stepped
    with the ego moved to it, its vehicles and lights (on the executor); the gate at ``gate_rate_hz`` and the
    heartbeat at its DBC cycle time on the send thread (an executor busy with SUMO never delays or stops them).
    Only the car's engage switch engages."""

    MODE = "car"

    def _check_mapping(self, mapping: CanMapping) -> None:
        if not mapping.driver_engage:
            raise ValueError(
                "parameter mapping.driver_engage: car mode needs the car's engage signal on the CAN "
                "bus (e.g. VEHICLE_STATUS.DriverEngage); without it nothing could engage"
            )

    def _open_buses(self) -> CanSender:
        jobs = [PeriodicJob("control", 1.0 / self._param("gate_rate_hz"), self._gate_job)]
        if self.heartbeat_period_s is not None:
            jobs.append(PeriodicJob("heartbeat", self.heartbeat_period_s, self._heartbeat_job))
        self.receiver = CanReceiver(self.can_settings, self.codec).open()
        try:
            return CanSender(self.can_settings, jobs).open()
        except CanBusUnavailable:
            self.receiver.bus.close()
            raise

    def _start(self) -> None:
        if self._param("engage_at_start"):
            self.get_logger().warning("engage_at_start is ignored in car mode: the car's engage switch engages")
        if self._param("use_sim_time"):
            self.get_logger().warning(
                "use_sim_time in car mode: the node clock comes from /clock; the command gate "
                "stops when it freezes, runs backwards or jumps"
            )
        self._cmd_lock = threading.Lock()
        self._new_cmd: tuple[float, np.ndarray] | None = None
        self._ego_in_sumo = False
        self.receiver.start()
        self.sim.warm_up(self._param("warm_up_s"))
        self.create_timer(self.dt_ns * 1e-9, self._car_tick)
        # the gate runs on the steady clock, so that a node clock that freezes or runs backwards is seen by it
        self.sender.start()

    def _car_tick(self) -> None:
        try:
            now = time.monotonic()
            est = self.fusion.update(self.receiver.snapshot(now))
            stamp = self.get_clock().now().to_msg()
            if est.valid:
                ego = est.state
                self.pub_ego.publish(encode_ego_state(ego, stamp))
                if not self._ego_in_sumo:
                    self._ego_in_sumo = self.sim.add_ego(ego[0], ego[1], ego[4], ego[2], self.ctx.route.code)
                else:
                    self.sim.move_ego(ego[0], ego[1], ego[4], ego[2])
            self.sim.step()
            self.pub_veh.publish(encode_vehicles(self.sim.vehicles(), stamp))
            self.pub_lights.publish(encode_lights(self.sim.traffic_lights(), stamp))
        except Exception as exc:  # noqa: BLE001 - the bridge keeps running; the gate brakes on stale input
            self.get_logger().error(f"bridge cycle failed: {exc!r}")

    def _gate_job(self, now: float) -> list:
        """Send thread, every 1 / ``gate_rate_hz`` of the steady clock: the latest new command through the gate.

        A failure here is counted by the sender (``producer_errors``) and sends nothing: the car's own
        command timeout brakes."""
        # ``now`` again, read beside the node clock: the thread may have waited since it took ``now``
        now, clock = read_clock_pair(time.monotonic, lambda: self.get_clock().now().nanoseconds * 1e-9)
        engage = self.arbiter.update(car_engage_signal(self.receiver.snapshot(now)), now)
        with self._cmd_lock:
            cmd, self._new_cmd = self._new_cmd, None
        latest = self.fusion.latest
        out = self.gate.update(
            now,
            None if cmd is None else (float(cmd[1][0]), float(cmd[1][1])),
            engage.engaged,
            latest.front_wheel_angle if latest is not None else None,
            stamp=None if cmd is None else cmd[0],
            clock=clock,
        )
        self._publish_engage_state(out)
        return [self.codec.encode_control(out.delta, out.a, out.enable, out.brake_request)]

    def _heartbeat_job(self, now: float) -> list:
        """Send thread, at the heartbeat's DBC cycle time: the gate's state (INIT before its first update)."""
        out = self.gate.last
        return [self.codec.encode_heartbeat(out.state_code if out is not None else 0)]

    def _command(self, stamp_ns: int, command: np.ndarray) -> None:
        with self._cmd_lock:
            self._new_cmd = (stamp_ns * 1e-9, command)

    def _engage_fields(self) -> dict:
        e = self.arbiter.state
        return {
            "engaged": e.engaged,
            "state": e.state,
            "reason": e.reason,
            "requested": e.requested,
            "driver_engage": e.driver_engage,
            "vehicle_ready": e.vehicle_ready,
        }

    def _diagnostics_source(self) -> tuple:
        out = self.gate.last
        return (
            self.get_clock().now().nanoseconds,
            self.receiver.snapshot(),
            self.fusion.latest,
            out,
            out is not None and out.enable,
        )


class SimBridgeNode(BridgeBase):
    """``mode: simulation``: the lock-step episode (:class:`LockStepLoop`) on a thread of its own, SUMO and the
    simulated car on a virtual CAN bus; this node is its :class:`~idc_bridge.lockstep.Io` (inputs, ``/clock``)."""

    MODE = "simulation"

    def _open_buses(self) -> CanSender:
        self.rx_bus = SupervisedBus(self.can_settings, self._stop)
        self.rx_bus.open_or_raise()
        try:
            return CanSender(self.can_settings, []).open()
        except CanBusUnavailable:
            self.rx_bus.close()
            raise

    def _start(self) -> None:
        self.engaged = bool(self._param("engage_at_start"))
        car = CanCar(
            self.codec,
            self.sender.submit,
            self.rx_bus,
            self.frames,
            self.fusion,
            self.heartbeat_period_s,
            self._param("frame_wait_s"),
            self.can_settings.receive_timeout_s,
            self._stop,
        )
        self.loop = LockStepLoop(
            self.lockstep_settings,
            self.dt_ns,
            self.gate,
            self,
            car,
            SumoWorld(self.sim, self.ctx),
            lambda: self.engaged,
        )
        self._thread = threading.Thread(target=self._run_guarded, daemon=True, name="bridge-lockstep")
        self._publish_engage_state(None)
        self.sender.start()
        self._thread.start()

    def _run_guarded(self) -> None:
        try:
            self.sim.warm_up(self._param("warm_up_s"))
            result = self.loop.run()
            if result is not None:
                self._finish(result)
        except Exception as exc:  # noqa: BLE001 - report, never hang the launcher
            self.get_logger().error(f"bridge loop failed: {exc!r}")
            self._finish({"outcome": "error", "error": repr(exc)})

    def _finish(self, result: dict) -> None:
        self.result = result
        self.pub_episode.publish(String(data=json.dumps(result)))
        self.get_logger().info(f"episode finished: {result}")

    def _stop_mode(self) -> None:
        self.loop.stop()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    # ------------------------------------------------------------------ Io of the lock-step loop

    def await_readers(self) -> None:
        """Until every subscriber the graph knows of each input is matched to it (at most ``MATCH_TIMEOUT_S``):
        the first step is not published before its readers (tracker, recorder) can receive it."""
        publishers = (self.pub_ego, self.pub_veh, self.pub_lights)
        deadline = time.monotonic() + MATCH_TIMEOUT_S
        last, since = None, time.monotonic()
        while time.monotonic() < deadline and not self._stop.is_set():
            counts = [(p.get_subscription_count(), self.count_subscribers(p.topic_name)) for p in publishers]
            if counts != last:  # discovery still going on: readers appear in the graph before they match
                last, since = counts, time.monotonic()
            elif (
                all(1 <= matched >= known for matched, known in counts) and time.monotonic() - since >= READERS_SETTLE_S
            ):
                return
            time.sleep(0.02)

    def publish_inputs(self, t_ns: int, ego: np.ndarray | None) -> None:
        stamp = _stamp(t_ns)
        if ego is not None:
            self.pub_ego.publish(encode_ego_state(ego, stamp))
        self.pub_veh.publish(encode_vehicles(self.sim.vehicles(), stamp))
        self.pub_lights.publish(encode_lights(self.sim.traffic_lights(), stamp))

    def tick(self, t_ns: int) -> None:
        self.pub_clock.publish(Clock(clock=_stamp(t_ns)))

    # ------------------------------------------------------------------ hooks

    def _command(self, stamp_ns: int, command: np.ndarray) -> None:
        self.loop.commands.put(stamp_ns, command)

    def _engage_request(self, accepted: bool, value) -> None:
        self.engaged = bool(value) if accepted else False
        if accepted:
            self._publish_engage_state(self.gate.last)

    def _engage_fields(self) -> dict:
        return {
            "engaged": self.engaged,
            "state": "ENGAGED" if self.engaged else "DISENGAGED",
            "reason": "simulation: engage_at_start or /idc/engage",
            "requested": self.engaged,
            "driver_engage": None,
            "vehicle_ready": None,
        }

    def _diagnostics_source(self) -> tuple:
        t_ns = self.loop.t_ns
        return (t_ns, self.frames.snapshot(t_ns * 1e-9), self.loop.estimate, self.gate.last, self.loop.got_command)


NODES = {"car": CarBridgeNode, "simulation": SimBridgeNode}


def BridgeNode(**kwargs) -> BridgeBase:  # noqa: N802 - builds the node of its mode, as a class would
    """The bridge node of the ``mode`` parameter (command line, parameter files or ``parameter_overrides``),
    built with ``kwargs`` (rclpy Node keyword arguments).

    ``mode`` is read by a short-lived node of the same name that declares nothing else, so a missing or unknown
    mode is refused before any bus is opened.

    Raises:
        ValueError: ``mode`` missing or not one of :data:`MODES`.
    """
    probe = Node(
        "bridge",
        **{
            **kwargs,
            "start_parameter_services": False,
            "enable_rosout": False,
            "automatically_declare_parameters_from_overrides": False,
        },
    )
    try:
        _declare_mode(probe)
        mode = _read_mode(probe)
    finally:
        probe.destroy_node()
    return NODES[mode](**kwargs)


def main(args: list[str] | None = None) -> int:
    # a bus that cannot be opened: one line naming interface and channel, exit status 1
    return run_node(BridgeNode, "bridge", args, refused=(CanBusUnavailable,))


if __name__ == "__main__":
    import sys

    sys.exit(main())
