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
   ``idc/traffic_lights`` (SUMO) stamped t, then ``/clock`` = t;
2. wait (wall clock, ``command_wait_s``) for the tracker's ``idc/control_cmd`` stamped t;
3. pass it through the command gate onto the CAN bus (CONTROL_CMD, and HEARTBEAT when its DBC period of
   simulation time has passed), through the send thread;
4. the car (``vehicle_sim``) integrates one step per CONTROL_CMD frame and answers with its state and
   RTK frames; the bridge fuses them into the ego state at t + step;
5. move the ego in SUMO to that state, step SUMO, judge the step (collision, off road, red light,
   passed) and publish the episode status on ``idc/episode`` (std_msgs/String, JSON, latched; with
   ``command_latency_ms``: the wall time from each step's ``/clock`` tick to its command).

Without a command in time the gate's stale-command brake takes over; the loop never blocks forever.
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

from idc_control.constraints import overlapping
from idc_control.msgs import decode_command, encode_ego_state, encode_lights, encode_vehicles
from idc_control.outcome import EpisodeJudge, unavoidable_ahead, unavoidable_behind
from idc_control.situation import TaskContext
from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.ros_params import declare_settings, freeze_parameters, read_settings, refuse_unknown_parameters
from idc_planning.scenario import load_scenario
from idc_planning.qos import BridgeInputQos
from idc_planning.spin_node import qos_profile, run_node

from .can_interface import (CanBusSettings, CanBusUnavailable, CanMapping, CanReceiver, CanSender, FrameTracker,
                            PeriodicJob, SupervisedBus, VehicleCanCodec, can_report, poll_interface_state)
from .command_gate import CommandGate, GateSettings
from .engage import EngageArbiter, car_engage_signal
from .fusion import EgoFusion, FusionSettings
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
    if mode == "simulation" and not (s.interface == "virtual"
                                     or (s.interface in ("socketcan", "socketcand") and s.channel.startswith("vcan"))):
        raise ValueError(f"parameter can.interface: simulation mode drives a simulated car, but {s.interface!r} "
                         f"channel {s.channel!r} may be a real bus; use 'virtual' (the default) or a socketcan "
                         "(or socketcand, e.g. idc_bridge.can_hub) vcan channel")
    return s


class BridgeNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("bridge", **kwargs)

        def d(name, value, descriptor):  # every parameter is read at start-up only
            descriptor.read_only = True
            self.declare_parameter(name, value, descriptor)

        d("scenario_file", DEFAULT_SCENARIO, ParameterDescriptor(description="scenario YAML (path or name)"))
        d("task", "left", ParameterDescriptor(description="ego task (its route in SUMO)"))
        d("mode", Parameter.Type.STRING, ParameterDescriptor(
            description="required, no default: simulation (lock-step with vehicle_sim, publishes /clock) or car "
                        "(wall clock, real CAN)", additional_constraints=f"one of {list(MODES)}"))
        d("gate_rate_hz", 50.0, ParameterDescriptor(description="car mode: command gate / CAN send rate [Hz]"))
        d("step_length_s", 0.1, ParameterDescriptor(description="simulation step [s]"))
        d("sumo_seed", 0, ParameterDescriptor(description="SUMO random seed"))
        d("sumo_backend", "libsumo", ParameterDescriptor(description="libsumo (in-process) or traci (sumo-gui)"))
        d("sumo_gui", False, ParameterDescriptor(description="watch in sumo-gui (traci backend)"))
        d("warm_up_s", 60.0, ParameterDescriptor(description="traffic warm-up before the ego enters [s]"))
        d("max_steps", 600, ParameterDescriptor(description="episode limit [steps]"))
        d("command_wait_s", 2.0, ParameterDescriptor(description="wall time to wait for a command [s]"))
        d("frame_wait_s", 2.0, ParameterDescriptor(description="wall time to wait for the car's frames [s]"))
        d("engage_at_start", False, ParameterDescriptor(
            description="simulation only: command gate engaged at start (ignored with a warning in car mode)"))
        declare_settings(self, CanBusSettings, "can.", defaults={"interface": "", "channel": ""})
        for prefix, cls in (("mapping.", CanMapping), ("fusion.", FusionSettings), ("gate.", GateSettings),
                            ("qos.", BridgeInputQos)):
            declare_settings(self, cls, prefix)
        refuse_unknown_parameters(self)
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        try:
            self.mode = p("mode")
        except ParameterUninitializedException:
            raise ValueError("parameter mode is required (no default): 'car' (the real car: CAN bus, wall clock, "
                             "engaged only by the car's engage switch) or 'simulation' (lock-step with vehicle_sim "
                             "on a virtual CAN bus)") from None
        if self.mode not in MODES:
            raise ValueError(f"parameter mode: expected 'simulation' or 'car', got {self.mode!r}")
        self.can_settings = bus_for_mode(read_settings(self, CanBusSettings, "can."), self.mode)
        mapping = read_settings(self, CanMapping, "mapping.")
        if self.mode == "car" and not mapping.driver_engage:
            raise ValueError("parameter mapping.driver_engage: car mode needs the car's engage signal on the CAN "
                             "bus (e.g. VEHICLE_STATUS.DriverEngage); without it nothing could engage")
        self.fusion_settings = read_settings(self, FusionSettings, "fusion.")
        self.gate = CommandGate(read_settings(self, GateSettings, "gate."))
        self.scenario = load_scenario(resolve_config(p("scenario_file")))
        self.ctx = TaskContext(self.scenario, p("task"))
        self.judge = EpisodeJudge(self.ctx)
        self.codec = VehicleCanCodec(mapping, resolve_config(mapping.dbc_file))
        self.fusion = EgoFusion(self.scenario.spec.geodetic_origin, mapping.steering_ratio, self.ctx.vehicle,
                                self.fusion_settings)
        self.frames = FrameTracker(self.codec, self.codec.vehicle_messages)
        self.heartbeat_period_s = self.codec.cycle_time_s(self.codec.refs["heartbeat_state"].message) \
            if "heartbeat_state" in self.codec.refs else None
        self._stop = threading.Event()
        self._cmd_lock = threading.Lock()
        self._open_buses(p("gate_rate_hz"))  # before SUMO starts: a bus that cannot be opened ends the start here
        self.sim = SumoSim(self.scenario, seed=p("sumo_seed"), backend=p("sumo_backend"), use_gui=p("sumo_gui"),
                           step_length=p("step_length_s"))
        self.dt_ns = int(round(p("step_length_s") * 1e9))
        self.engaged = bool(p("engage_at_start")) and self.mode == "simulation"
        if self.mode == "car" and p("engage_at_start"):
            self.get_logger().warning("engage_at_start is ignored in car mode: the car's engage switch engages")
        if self.mode == "car" and p("use_sim_time"):
            self.get_logger().warning("use_sim_time in car mode: the node clock comes from /clock; the command gate "
                                      "stops when it freezes, runs backwards or jumps")
        self.arbiter = EngageArbiter()
        self._engage_msg: str | None = None
        self._cmd: tuple[int, np.ndarray] | None = None
        self._cmd_event = threading.Event()
        self._sim_t_ns = 0  # simulation mode: the time of the step in progress [ns]
        self._sim_est = None  # simulation mode: the latest ego estimate
        self._sim_got_cmd = False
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
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                          clock=RosClock(clock_type=ClockType.STEADY_TIME))
        freeze_parameters(self)
        self._thread = threading.Thread(target=self._run_guarded, daemon=True, name="bridge-lockstep")
        if self.mode == "simulation":
            self._publish_engage_state(None)
            self.sender.start()
            self._thread.start()
        else:
            self._start_car_mode()

    def _open_buses(self, gate_rate_hz: float) -> None:
        """Open the CAN side (raises :class:`CanBusUnavailable` naming interface and channel).

        Car mode: a receive thread (:class:`CanReceiver`) and a send thread (:class:`CanSender`) with the gate
        at ``gate_rate_hz`` and the heartbeat at its DBC cycle time. Simulation: the lock-step loop receives
        itself and hands its frames to the send thread. Every bus is reopened with backoff after a failure."""
        self.receiver = None
        self.rx_bus = None
        if self.mode == "car":
            jobs = [PeriodicJob("control", 1.0 / gate_rate_hz, self._gate_job)]
            if self.heartbeat_period_s is not None:
                jobs.append(PeriodicJob("heartbeat", self.heartbeat_period_s, self._heartbeat_job))
            self.receiver = CanReceiver(self.can_settings, self.codec).open()
        else:
            jobs = []
            self.rx_bus = SupervisedBus(self.can_settings, self._stop)
            self.rx_bus.open_or_raise()
        try:
            self.sender = CanSender(self.can_settings, jobs).open()
        except CanBusUnavailable:
            (self.receiver.bus if self.receiver is not None else self.rx_bus).close()
            raise

    # ------------------------------------------------------------------ car mode (wall clock)

    def _start_car_mode(self) -> None:
        """Wall-clock stepping: CAN receive thread, 10 Hz SUMO + publishing on the executor; the gate and the
        CAN frames on the send thread (an executor busy with SUMO never delays or stops them)."""
        self._new_cmd: tuple[float, np.ndarray] | None = None
        self._ego_in_sumo = False
        self.receiver.start()
        self.sim.warm_up(self.get_parameter("warm_up_s").value)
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
        clock = self.get_clock().now().nanoseconds * 1e-9
        engage = self.arbiter.update(car_engage_signal(self.receiver.snapshot(now)), now)
        with self._cmd_lock:
            cmd, self._new_cmd = self._new_cmd, None
        latest = self.fusion.latest
        out = self.gate.update(now, None if cmd is None else (float(cmd[1][0]), float(cmd[1][1])), engage.engaged,
                               latest.front_wheel_angle if latest is not None else None,
                               stamp=None if cmd is None else cmd[0], clock=clock)
        self._publish_engage_state(out)
        return [self.codec.encode_control(out.delta, out.a, out.enable, out.brake_request)]

    def _heartbeat_job(self, now: float) -> list:
        """Send thread, at the heartbeat's DBC cycle time: the gate's state (INIT before its first update)."""
        out = self.gate.last
        return [self.codec.encode_heartbeat(out.state_code if out is not None else 0)]

    def engage_state(self) -> dict:
        """What ``idc/engage_state`` says now (see the module doc)."""
        out = self.gate.last
        if self.mode == "car":
            e = self.arbiter.state
            state = {"engaged": e.engaged, "state": e.state, "reason": e.reason, "requested": e.requested,
                     "driver_engage": e.driver_engage, "vehicle_ready": e.vehicle_ready}
        else:
            state = {"engaged": self.engaged, "state": "ENGAGED" if self.engaged else "DISENGAGED",
                     "reason": "simulation: engage_at_start or /idc/engage", "requested": self.engaged,
                     "driver_engage": None, "vehicle_ready": None}
        return {"mode": self.mode, **state, "gate_state": out.state if out else "INIT",
                "gate_reason": out.reason if out else "not started"}

    def _publish_engage_state(self, out) -> None:
        """Publish the engage state when it changed (the gate's reason counts only while it is stopping)."""
        state = self.engage_state()
        key = json.dumps({**state, "gate_reason": out.reason if out is not None and out.state == "STOPPING" else ""})
        if key != self._engage_msg:
            self._engage_msg = key
            self.pub_engage.publish(String(data=json.dumps(state)))
            self.get_logger().info(f"engage state: {state['state']} ({state['reason']}); gate {state['gate_state']}: "
                                   f"{state['gate_reason']}")

    # ------------------------------------------------------------------ callbacks (cache only)

    def _on_cmd(self, msg: JointTrajectory) -> None:
        try:
            seq = decode_command(msg)
        except ValueError as exc:
            self.get_logger().error(f"command rejected: {exc}")
            return
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self._cmd = (stamp_ns, seq[0])
        with self._cmd_lock:
            self._new_cmd = (stamp_ns * 1e-9, seq[0])
        self._cmd_event.set()

    def _on_engage(self, msg: Bool) -> None:
        """A request only: in car mode the car's engage switch decides (:class:`EngageArbiter`)."""
        if not self.arbiter.request(msg.data):
            self.get_logger().error(self.arbiter.last_refusal)
            self.engaged = False
        elif self.mode == "simulation":
            self.engaged = bool(msg.data)
            self._publish_engage_state(self.gate.last)

    # ------------------------------------------------------------------ the lock-step loop

    def _send_step(self, t_ns: int, frames) -> None:
        """Simulation: hand one step's frames to the send thread, with the heartbeat when its DBC period
        (simulation time) has passed since the last one."""
        frames = list(frames)
        period_ns = None if self.heartbeat_period_s is None else int(round(self.heartbeat_period_s * 1e9))
        if period_ns is not None and (self._hb_t_ns is None or t_ns - self._hb_t_ns >= period_ns):
            self._hb_t_ns = t_ns
            out = self.gate.last
            frames.append(self.codec.encode_heartbeat(out.state_code if out is not None else 1))
        self.sender.submit(frames)

    def _await_readers(self, publishers, timeout_s: float) -> None:
        """Until every subscriber the graph knows of each of ``publishers`` is matched to it (at most
        ``timeout_s``): the lock-step's first step is not published before its readers (tracker, recorder) can
        receive it."""
        deadline = time.monotonic() + timeout_s
        last, since = None, time.monotonic()
        while time.monotonic() < deadline and not self._stop.is_set():
            counts = [(p.get_subscription_count(), self.count_subscribers(p.topic_name)) for p in publishers]
            if counts != last:  # discovery still going on: readers appear in the graph before they match
                last, since = counts, time.monotonic()
            elif all(1 <= matched >= known for matched, known in counts) and \
                    time.monotonic() - since >= READERS_SETTLE_S:
                return
            time.sleep(0.02)

    def _await_frames(self, t: float) -> bool:
        """Feed the car's frames (stamped ``t``) until each vehicle message arrived once."""
        missing = set(self.codec.vehicle_messages)
        ids = {self.codec.db.get_message_by_name(m).frame_id: m for m in missing}
        deadline = time.monotonic() + self.get_parameter("frame_wait_s").value
        timeout = self.can_settings.receive_timeout_s
        while missing and time.monotonic() < deadline and not self._stop.is_set():
            bus = self.rx_bus.get()
            if bus is None:
                continue
            try:
                f = bus.recv(timeout=timeout)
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

    def _publish_inputs(self, t_ns: int, ego, valid: bool) -> None:
        stamp = _stamp(t_ns)
        if valid:
            self.pub_ego.publish(encode_ego_state(ego, stamp))
        self.pub_veh.publish(encode_vehicles(self.sim.vehicles(), stamp))
        self.pub_lights.publish(encode_lights(self.sim.traffic_lights(), stamp))

    def _lights(self) -> dict[str, str]:
        return self.sim.light_states()

    def _run_guarded(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - report, never hang the launcher
            self.get_logger().error(f"bridge loop failed: {exc!r}")
            self._finish({"outcome": "error", "error": repr(exc)})

    def _run(self) -> None:
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.sim.warm_up(p("warm_up_s"))
        t_ns = 0
        self._hb_t_ns = None
        self._send_step(0, [])  # the first heartbeat: the car answers with its state frames
        if not self._await_frames(0.0):
            raise RuntimeError("no frames from the car (is vehicle_sim on the same CAN channel?)")
        est = self._sim_est = self.fusion.update(self.frames.snapshot(0.0))
        ego = est.state
        if not est.valid:
            raise RuntimeError(f"initial ego state invalid: {est.reason}")
        veh = self.sim.vehicles()
        # The ego enters where traffic is: SUMO vehicles it would overlap, hit even braking fully, or that could not
        # stop behind it make room.
        clear = (set(overlapping(ego, veh.x, veh.y, veh.heading, 4.0)) | set(unavoidable_ahead(ego, veh, self.ctx))
                 | set(unavoidable_behind(ego, veh, self.ctx)))
        self.sim.remove_vehicles([veh.ids[i] for i in sorted(clear)])
        self.sim.add_ego(ego[0], ego[1], ego[4], ego[2], self.ctx.route.code)
        self.sim.step()
        self._await_readers((self.pub_ego, self.pub_veh, self.pub_lights), MATCH_TIMEOUT_S)
        steps, engaged_once = 0, False
        latencies: list[float] = []  # wall time from each /clock tick to the command stamped at it [ms]
        while not self._stop.is_set():
            t = t_ns * 1e-9
            self._sim_t_ns = t_ns
            self._publish_inputs(t_ns, ego, est.valid)
            time.sleep(0.002)  # inputs before the clock tick that makes the tracker use them
            self._cmd_event.clear()
            self.pub_clock.publish(Clock(clock=_stamp(t_ns)))
            ticked = time.perf_counter()
            cmd = self._wait_command(t_ns, p("command_wait_s"))
            if cmd is not None:
                latencies.append((time.perf_counter() - ticked) * 1e3)
            engaged = self.engaged
            if not engaged_once and engaged:  # the gate engages on a rising edge
                self.gate.update(t, None, False)
                engaged_once = True
            out = self.gate.update(t, None if cmd is None else (float(cmd[1][0]), float(cmd[1][1])), engaged,
                                   stamp=None if cmd is None else cmd[0])
            self._send_step(t_ns, [self.codec.encode_control(out.delta, out.a, out.enable, out.brake_request)])
            red_before = self.judge.red_wall(ego, self._lights())
            t_ns += self.dt_ns
            if not self._await_frames(t_ns * 1e-9):
                raise RuntimeError("the car stopped answering")
            est = self._sim_est = self.fusion.update(self.frames.snapshot(t_ns * 1e-9))
            self._sim_t_ns, self._sim_got_cmd = t_ns, cmd is not None
            if est.valid:
                ego = est.state
                self.sim.move_ego(ego[0], ego[1], ego[4], ego[2])
            self.sim.step()
            steps += 1
            outcome = self.judge.judge(ego, self.sim.vehicles(), red_before)
            if outcome is None and steps >= p("max_steps"):
                outcome = "timeout"
            if outcome is not None:
                self._finish({"outcome": outcome, "steps": steps, "time_s": steps * self.dt_ns * 1e-9,
                              "sumo_events": len(self.sim.events),
                              "command_latency_ms": [round(x, 4) for x in latencies]})
                return

    def _wait_command(self, t_ns: int, wait_s: float) -> tuple[float, np.ndarray] | None:
        """The first command stamped at or after ``t_ns``: (stamp [s], command)."""
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not self._stop.is_set():
            c = self._cmd
            if c is not None and c[0] >= t_ns:
                return c[0] * 1e-9, c[1]
            self._cmd_event.wait(timeout=0.01)
            self._cmd_event.clear()
        return None

    def _publish_diagnostics(self) -> None:
        """1 Hz (steady clock), both modes: the bridge, its CAN bus and the fusion on ``/diagnostics``."""
        try:
            self.pub_diag.publish(self.diagnostics())
        except Exception as exc:  # noqa: BLE001 - a report that fails must not end the node
            self.get_logger().error(f"diagnostics failed: {exc!r}", throttle_duration_sec=5.0)

    def diagnostics(self) -> DiagnosticArray:
        """Three statuses, stamped (car: node clock; simulation: the step's time): ``<node>: bridge`` (gate,
        engage, every refusal counted), ``<node>: can`` (:func:`can_report`) and ``<node>: fusion``."""
        if self.mode == "car":
            t_ns = self.get_clock().now().nanoseconds
            snap = self.receiver.snapshot()
            est, out = self.fusion.latest, self.gate.last
            got_cmd = out is not None and out.enable
        else:
            t_ns, snap = self._sim_t_ns, self.frames.snapshot(self._sim_t_ns * 1e-9)
            est, out, got_cmd = self._sim_est, self.gate.last, self._sim_got_cmd
        name = self.get_name()
        valid = est is not None and est.valid
        bridge = DiagnosticStatus(name=f"{name}: bridge", hardware_id="idc")
        bridge.level = DiagnosticStatus.OK if valid and got_cmd else DiagnosticStatus.WARN
        bridge.message = "ok" if valid and got_cmd else (
            "no ego estimate yet" if est is None else est.reason if not est.valid else
            "not engaged" if out is None or not out.enable else "no command in time")
        engage = self.engage_state()
        kv = {"gate": out.reason if out else "not started", "gate_state": out.state if out else "INIT",
              "ego_valid": str(valid), "sumo_events": str(len(self.sim.events)), "sim_time_s": f"{t_ns * 1e-9:.1f}",
              "engage_state": engage["state"], "engage_reason": engage["reason"]}
        kv.update(self.rejections())
        if est is not None and est.note:
            kv["fusion.note"] = est.note
        if self.gate.last_refusal:
            kv["gate.last_refusal"] = self.gate.last_refusal
        bridge.values = [KeyValue(key=k, value=v) for k, v in kv.items()]

        level, message, can_kv = can_report(snap, self.sender.snapshot_stats())
        if snap.bus_state != self._bus_state:
            self.get_logger().warning(f"CAN bus state {self._bus_state} -> {snap.bus_state} "
                                      f"({self.can_settings.interface} {self.can_settings.channel})")
            self._bus_state = snap.bus_state
        can_st = DiagnosticStatus(name=f"{name}: can", hardware_id=f"{self.can_settings.interface}:"
                                                                    f"{self.can_settings.channel}",
                                  level=bytes([level]), message=message,
                                  values=[KeyValue(key=k, value=v) for k, v in can_kv.items()])

        fusion = DiagnosticStatus(name=f"{name}: fusion", hardware_id="idc")
        fusion.level = DiagnosticStatus.OK if valid else DiagnosticStatus.WARN
        fusion.message = "ok" if valid else ("no ego estimate yet" if est is None else est.reason)
        fkv = {"valid": str(valid), "rtk_rejected": str(self.fusion.rejected.get("rtk_jump", 0)),
               "last_rejection": self.fusion.last_rejection or ""}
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

    def _finish(self, result: dict) -> None:
        self.result = result
        self.pub_episode.publish(String(data=json.dumps(result)))
        self.get_logger().info(f"episode finished: {result}")

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self.sender.stop()
        if self.receiver is not None:
            self.receiver.stop()
        try:
            self.sim.close()
        finally:
            if self.rx_bus is not None:
                self.rx_bus.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    # a bus that cannot be opened: one line naming interface and channel, exit status 1
    return run_node(BridgeNode, "bridge", args, refused=(CanBusUnavailable,))


if __name__ == "__main__":
    import sys

    sys.exit(main())
