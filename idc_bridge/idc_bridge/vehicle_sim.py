"""The simulated car on the CAN bus (functional core: no ROS).

:class:`SimulatedCar` is deterministic and thread-free: ``receive(frame, now)`` takes CONTROL_CMD frames
(decoded and checked by the same :class:`VehicleCanCodec` and :class:`MessageValidity` as the bridge),
``step(dt, command)`` integrates :func:`idc_control.vehicle.ego_step` (the one ego model) in substeps of
``substep_s`` (default 0.01 s = 100 Hz; the model is the paper's 10 Hz discretization, finer substeps only
make it closer to the continuous model), and ``frames(now)`` returns VEHICLE_STATE and RTK frames at their
DBC cycle times, optionally with Gaussian sensor noise, and the VEHICLE_STATUS frame with the driver's engage
switch (``driver_engage``, off at start; a test presses it with :meth:`SimulatedCar.set_driver_engage`) and
the drive-by-wire ready flag (``vehicle_ready``).

Actuators: optional first-order lag ``x += (target - x) (1 - exp(-h / tau))`` for the front-wheel angle and
the acceleration (``tau = 0``: off), limited to the :class:`VehicleParams` actuator limits.

Command semantics (what a generic drive-by-wire gateway does):

* valid CONTROL_CMD with ``Enable = 1``: follow it; ``BrakeRequest = 1`` caps the acceleration at 0;
* ``Enable = 0``, or no valid CONTROL_CMD (never received, timed out after ``timeout_factor`` cycle times,
  bad counter/checksum): the car is "disabled": ``disabled_mode = coast`` holds the steering and applies
  no acceleration (rolls on), ``hold`` brakes at ``hold_decel_mps2`` to standstill and holds it
  (a test track's DBW safety behaviour).

:func:`run_vehicle_sim` runs a car on a python-can bus (one bus for receive and send; physics follows the
clock: each tick integrates the measured elapsed time); :class:`VehicleSimRunner` runs it in a thread.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal, NamedTuple

import can
import numpy as np

from idc_control.vehicle import VehicleParams, ego_step
from idc_planning.scenario import GeodeticOrigin
from idc_planning.settings import setting

from .can_interface import CanBusSettings, CanMapping, FrameTracker, SupervisedBus, VehicleCanCodec, _Worker, create_bus
from .geodesy import LeverArm, cg_pose_to_rtk


@dataclass(frozen=True)
class SimSettings:
    substep_s: float = setting(0.01, gt=0.0, le=0.1, doc="integration step of ego_step and runner tick [s]")
    max_step_s: float = setting(0.5, gt=0.0, le=5.0, doc="longest interval one step() integrates (stalls) [s]")
    steering_time_constant_s: float = setting(0.0, ge=0.0, le=5.0, doc="front-wheel angle lag (0 = off) [s]")
    accel_time_constant_s: float = setting(0.0, ge=0.0, le=5.0, doc="acceleration lag (0 = off) [s]")
    disabled_mode: Literal["coast", "hold"] = setting("coast", doc="disabled/no command: coast or brake and hold")
    hold_decel_mps2: float = setting(2.0, gt=0.0, le=10.0, doc="braking of the 'hold' mode [m/s^2]")
    lever_arm: LeverArm = setting(LeverArm(), doc="GNSS antenna position relative to the CG")
    fix_quality: int = setting(4, ge=0, le=15, doc="fix quality code sent (4 = RTK fixed)")
    speed_noise_mps: float = setting(0.0, ge=0.0, doc="std of the speed signal noise [m/s]")
    yaw_rate_noise_rps: float = setting(0.0, ge=0.0, doc="std of the yaw-rate noise [rad/s]")
    steering_noise_rad: float = setting(0.0, ge=0.0, doc="std of the steering-wheel angle noise [rad]")
    position_noise_m: float = setting(0.0, ge=0.0, doc="std of the RTK position noise per axis [m]")
    heading_noise_rad: float = setting(0.0, ge=0.0, doc="std of the RTK heading noise [rad]")
    seed: int = setting(0, ge=0, doc="noise seed")


class CarCommand(NamedTuple):
    delta: float  # front-wheel angle [rad]
    a: float  # [m/s^2]
    enable: bool = True
    brake_request: bool = False


class SimulatedCar:
    """A car driven by CONTROL_CMD frames and reporting its state in CAN frames; no threads, no bus."""

    def __init__(
        self,
        codec: VehicleCanCodec,
        origin: GeodeticOrigin,
        params: VehicleParams = VehicleParams(),
        settings: SimSettings = SimSettings(),
        state: np.ndarray | None = None,
    ) -> None:
        self.codec = codec
        self.origin = origin
        self.params = params
        self.s = settings
        self.steering_ratio = codec.mapping.steering_ratio
        self.state = np.zeros(6) if state is None else np.asarray(state, dtype=float).copy()
        self.delta = 0.0  # actual front-wheel angle [rad]
        self.a = 0.0  # actual acceleration [m/s^2]
        self.time = 0.0  # integrated time [s]
        self.commands = FrameTracker(codec, codec.command_messages)
        self._cmd_msg = codec.message_of("cmd_front_wheel_angle")
        self._due: dict[str, float] = {}
        self._rng = np.random.default_rng(settings.seed)
        self._fix_messages = set(codec.messages_for(("latitude", "longitude", "heading", "altitude", "fix_quality")))
        self._fix_counter = -1  # the RTK messages of one fix carry the same counter
        self.driver_engage = False  # the driver's engage switch
        self.vehicle_ready = True  # drive-by-wire ready (no fault, no override)

    def set_driver_engage(self, on: bool, ready: bool = True) -> None:
        """Switch the driver's engage switch on or off (and set the drive-by-wire ready flag)."""
        self.driver_engage, self.vehicle_ready = bool(on), bool(ready)

    # -- command side

    def receive(self, frame: can.Message, now: float) -> None:
        self.commands.handle(frame, now)

    def command(self, now: float) -> CarCommand | None:
        """The valid command at ``now`` (None: none, stale or invalid)."""
        snap = self.commands.snapshot(now)
        if not snap.validity[self._cmd_msg].valid:
            return None
        q = snap.quantities
        return CarCommand(
            q["cmd_front_wheel_angle"],
            q["cmd_acceleration"],
            bool(q.get("cmd_enable", 1.0)),
            bool(q.get("cmd_brake_request", 0.0)),
        )

    # -- physics

    def _targets(self, cmd: CarCommand | None) -> tuple[float, float]:
        p = self.params
        if cmd is None or not cmd.enable or not (math.isfinite(cmd.delta) and math.isfinite(cmd.a)):
            return self.delta, (0.0 if self.s.disabled_mode == "coast" else -self.s.hold_decel_mps2)
        a = min(max(cmd.a, p.a_min), p.a_max)
        if cmd.brake_request:
            a = min(a, 0.0)
        return min(max(cmd.delta, -p.delta_max), p.delta_max), a

    def step(self, dt: float, command: CarCommand | None) -> np.ndarray:
        """Integrate ``dt`` seconds (at most ``max_step_s``) under ``command``; returns the state."""
        if not (dt > 0.0):
            return self.state
        dt = min(dt, self.s.max_step_s)
        n = max(1, math.ceil(dt / self.s.substep_s - 1e-9))
        h = dt / n
        d_goal, a_goal = self._targets(command)
        ks = 1.0 - math.exp(-h / self.s.steering_time_constant_s) if self.s.steering_time_constant_s > 0 else 1.0
        ka = 1.0 - math.exp(-h / self.s.accel_time_constant_s) if self.s.accel_time_constant_s > 0 else 1.0
        for _ in range(n):
            self.delta += (d_goal - self.delta) * ks
            self.a += (a_goal - self.a) * ka
            self.state = ego_step(self.state, np.array([self.delta, self.a]), self.params, dt=h)
        self.time += dt
        return self.state

    # -- sensor side

    def sensor_values(self) -> dict[str, float]:
        """What the sensors report now (SI, GNSS conventions for the RTK quantities), noise included."""
        s, x, r = self.s, self.state, self._rng
        noise = lambda std: float(r.normal(0.0, std)) if std > 0 else 0.0  # noqa: E731
        px, py = x[0] + noise(s.position_noise_m), x[1] + noise(s.position_noise_m)
        lat, lon, alt, heading = cg_pose_to_rtk(px, py, x[4] + noise(s.heading_noise_rad), self.origin, s.lever_arm)
        return {
            "speed": float(x[2]) + noise(s.speed_noise_mps),
            "yaw_rate": float(x[5]) + noise(s.yaw_rate_noise_rps),
            "steering_wheel_angle": self.delta * self.steering_ratio + noise(s.steering_noise_rad),
            "latitude": lat,
            "longitude": lon,
            "altitude": alt,
            "heading": heading,
            "fix_quality": float(s.fix_quality),
            "driver_engage": float(self.driver_engage),
            "vehicle_ready": float(self.vehicle_ready),
        }

    def frames(self, now: float) -> list[can.Message]:
        """The frames due at ``now`` (each message at its DBC cycle time; all of them on the first call)."""
        out = []
        values = None
        new_fix = False
        for name in self.codec.vehicle_messages:
            due = self._due.get(name, now)
            if now + 1e-9 < due:
                continue
            period = self.codec.cycle_time_s(name)
            due += period
            self._due[name] = due if due > now else now + period
            if values is None:
                values = self.sensor_values()
            q = {k: v for k, v in values.items() if self.codec.message_of(k) == name}
            counter = None
            if name in self._fix_messages:
                if not new_fix:
                    self._fix_counter, new_fix = self._fix_counter + 1, True
                counter = self._fix_counter
            out.append(self.codec.encode(name, q, counter=counter))
        return out


def run_vehicle_sim(
    bus_settings: CanBusSettings,
    mapping: CanMapping,
    scenario,
    settings: SimSettings = SimSettings(),
    params: VehicleParams = VehicleParams(),
    initial_state: np.ndarray | None = None,
    stop_event: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    bus_factory: Callable[[CanBusSettings], can.BusABC] = create_bus,
    car: SimulatedCar | None = None,
    lock: threading.Lock | None = None,
    duration_s: float | None = None,
) -> SimulatedCar:
    """Run a simulated car on a bus until ``stop_event`` is set (or ``duration_s`` passed); returns the car.

    ``scenario``: a Scenario (its ``spec.geodetic_origin`` is used) or a GeodeticOrigin. Bus errors are
    survived (the bus is reopened with backoff).
    """
    origin = scenario.spec.geodetic_origin if hasattr(scenario, "spec") else scenario
    if car is None:
        car = SimulatedCar(VehicleCanCodec(mapping), origin, params, settings, initial_state)
    stop = stop_event or threading.Event()
    lock = lock or threading.Lock()
    sup = SupervisedBus(bus_settings, stop, bus_factory, clock)
    h = car.s.substep_s
    t0 = t_last = next_tick = clock()
    try:
        while not stop.is_set() and (duration_s is None or clock() - t0 < duration_s):
            bus = sup.get()
            if bus is None:
                continue
            try:
                now = clock()
                while now < next_tick:
                    frame = bus.recv(timeout=next_tick - now)
                    now = clock()
                    if frame is not None:
                        with lock:
                            car.receive(frame, now)
                with lock:
                    car.step(now - t_last, car.command(now))
                    frames = car.frames(now)
                t_last = now
                for f in frames:
                    bus.send(f, timeout=bus_settings.send_timeout_s)
                sup.ok()
            except Exception as exc:  # noqa: BLE001 - CanError, OSError ...: reopen and go on
                sup.fail(exc, "vehicle sim")
            next_tick += h
            if next_tick < now:
                next_tick = now + h
    finally:
        sup.close()
    return car


class VehicleSimRunner(_Worker):
    """:func:`run_vehicle_sim` in a thread; ``state()`` reads the car's state safely."""

    name = "vehicle-sim"

    def __init__(
        self,
        bus_settings: CanBusSettings,
        mapping: CanMapping,
        scenario,
        settings: SimSettings = SimSettings(),
        params: VehicleParams = VehicleParams(),
        initial_state: np.ndarray | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        origin = scenario.spec.geodetic_origin if hasattr(scenario, "spec") else scenario
        self.car = SimulatedCar(VehicleCanCodec(mapping), origin, params, settings, initial_state)
        self.bus_settings, self.mapping, self.clock = bus_settings, mapping, clock
        self.lock = threading.Lock()

    def _run(self) -> None:
        run_vehicle_sim(
            self.bus_settings,
            self.mapping,
            self.car.origin,
            stop_event=self._stop,
            clock=self.clock,
            car=self.car,
            lock=self.lock,
        )

    def state(self) -> np.ndarray:
        with self.lock:
            return self.car.state.copy()

    def set_driver_engage(self, on: bool, ready: bool = True) -> None:
        """The driver's engage switch (and the drive-by-wire ready flag) of the running car."""
        with self.lock:
            self.car.set_driver_engage(on, ready)
