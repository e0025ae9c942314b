"""The command gate: the last line before the CAN bus (functional core: no ROS).

:meth:`CommandGate.update` is called at the CONTROL_CMD rate with the command received since the previous
call (or None) and the engage switch, and returns what goes on the bus. Guarantees, for ANY input sequence
(NaN/inf, huge values, time going backwards or jumping), checked by property tests:

* every output is finite, ``|delta| <= max_front_wheel_angle_rad``, ``a_min <= a <= a_max``;
* while the output is enabled, between consecutive outputs ``|delta_k - delta_k-1| <= max_angle_rate * dt``
  and ``|a_k - a_k-1| <= max_jerk * dt``, with ``dt = clip(now_k - t_k-1, 0, max_step_s)`` (``t`` = the last
  finite ``now``). Time going backwards therefore allows no change at all; a jump forward allows at most
  one ``max_step_s`` worth of change.

States (``GateOutput.state``, also the HEARTBEAT ``State`` code):

* ``DISENGAGED`` (1): ``enable = False``, ``brake_request = False``, ``a = 0``; ``delta`` follows the
  measured front-wheel angle when given (so engaging is bumpless), else holds. The car ignores the command.
  With ``start_disengaged`` the gate also stays here after start until it sees ``engaged`` go from False to
  True, so a latched "engaged" from an earlier session does not engage the car.
* ``ENGAGED`` (2): the command, clipped to the limits, approached at the rate limits.
* ``STOPPING`` (3): no command for ``command_timeout_s``, a non-finite command or a non-finite clock:
  ``enable = True``, ``brake_request = True``, steering held, acceleration ramped (at the jerk limit) to
  ``min(last output, -brake_decel_mps2)`` (it never brakes less than it already did). With ``latch_stop``
  it stays there until the driver disengages (``engaged`` False), then a new engage edge is needed; else a
  fresh valid command resumes control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from idc_planning.settings import setting

STATE_CODES = {"INIT": 0, "DISENGAGED": 1, "ENGAGED": 2, "STOPPING": 3}


@dataclass(frozen=True)
class GateSettings:
    max_front_wheel_angle_rad: float = setting(0.4, gt=0.0, le=1.0, doc="front-wheel angle limit [rad]")
    max_angle_rate_rps: float = setting(0.5, gt=0.0, le=5.0, doc="front-wheel angle rate limit [rad/s]")
    a_min_mps2: float = setting(-3.0, lt=0.0, ge=-10.0, doc="strongest deceleration passed [m/s^2]")
    a_max_mps2: float = setting(1.5, gt=0.0, le=10.0, doc="strongest acceleration passed [m/s^2]")
    max_jerk_mps3: float = setting(5.0, gt=0.0, le=100.0, doc="acceleration rate limit [m/s^3]")
    command_timeout_s: float = setting(0.3, gt=0.0, le=5.0, doc="no command for this long -> brake request [s]")
    brake_decel_mps2: float = setting(2.0, gt=0.0, le=10.0, doc="deceleration of the stale-command stop [m/s^2]")
    max_step_s: float = setting(0.1, gt=0.0, le=1.0, doc="largest time step the rate limits use [s]")
    start_disengaged: bool = setting(True, doc="after start, engage only on a False -> True edge of 'engaged'")
    latch_stop: bool = setting(True, doc="after a stop, stay stopped until disengaged and engaged again")

    def __post_init__(self) -> None:
        if -self.brake_decel_mps2 < self.a_min_mps2:
            raise ValueError(f"brake_decel_mps2 {self.brake_decel_mps2} exceeds -a_min_mps2 {-self.a_min_mps2}")


@dataclass(frozen=True)
class GateOutput:
    delta: float  # front-wheel angle [rad]
    a: float  # acceleration [m/s^2]
    enable: bool
    brake_request: bool
    reason: str
    state: str = "DISENGAGED"

    @property
    def state_code(self) -> int:
        return STATE_CODES[self.state]


def _finite(*v) -> bool:
    try:
        return all(math.isfinite(float(x)) for x in v)
    except (TypeError, ValueError, OverflowError):
        return False


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


class CommandGate:
    def __init__(self, settings: GateSettings = GateSettings()) -> None:
        self.s = settings
        self._t: float | None = None  # last finite clock value
        self._delta = 0.0
        self._a = 0.0
        self._target: tuple[float, float] | None = None
        self._cmd_time: float | None = None
        self._armed = not settings.start_disengaged  # an engage edge was seen (or not required)
        self._prev_engaged = settings.start_disengaged  # a True at start is not an edge
        self._stopping = False
        self._fault = ""
        self.last: GateOutput | None = None

    def update(self, now: float, command: tuple[float, float] | None, engaged: bool,
               measured_delta: float | None = None) -> GateOutput:
        s = self.s
        clock_ok = _finite(now)
        if clock_ok:
            now = float(now)
            dt = 0.0 if self._t is None else _clip(now - self._t, 0.0, s.max_step_s)
            if self._cmd_time is not None and now < self._cmd_time:
                self._cmd_time = now  # clock went backwards: re-anchor (the command keeps one timeout)
            self._t = now
        else:
            dt = 0.0
        engaged = bool(engaged)
        if engaged and not self._prev_engaged:
            self._armed = True
        self._prev_engaged = engaged

        # the new command
        if command is not None:
            try:
                d, a = command
            except (TypeError, ValueError):
                d, a = math.nan, math.nan
            if _finite(d, a) and clock_ok:
                self._target = (_clip(float(d), -s.max_front_wheel_angle_rad, s.max_front_wheel_angle_rad),
                                _clip(float(a), s.a_min_mps2, s.a_max_mps2))
                self._cmd_time = now
                if not s.latch_stop and self._stopping:
                    self._stopping = False
            elif engaged and self._armed:
                self._stop("non-finite command" if clock_ok else "non-finite clock")
        if not clock_ok and engaged and self._armed:
            self._stop("non-finite clock")

        if not engaged or not self._armed:
            self._stopping = False
            self._target = None  # a new engage needs a new command
            self._cmd_time = None
            if measured_delta is not None and _finite(measured_delta):
                self._delta = _clip(float(measured_delta), -s.max_front_wheel_angle_rad, s.max_front_wheel_angle_rad)
            self._a = 0.0
            reason = "waiting for an engage edge" if engaged else "disengaged"
            return self._out(False, False, reason, "DISENGAGED")

        if not self._stopping:
            if self._cmd_time is None and clock_ok:
                self._cmd_time = now  # just engaged: the first command has one timeout to arrive
            if clock_ok and self._cmd_time is not None and now - self._cmd_time > s.command_timeout_s:
                self._stop(f"command timeout ({now - self._cmd_time:.3f} s > {s.command_timeout_s} s)"
                           if self._target is not None else "no command since engage")
        if self._stopping:
            a_goal = min(self._a, -s.brake_decel_mps2)
            self._a = self._ramp(self._a, a_goal, s.max_jerk_mps3 * dt)
            return self._out(True, True, self._fault, "STOPPING")
        if self._target is None:  # engaged, first command not yet in (grace period)
            self._a = self._ramp(self._a, 0.0, s.max_jerk_mps3 * dt)
            return self._out(True, False, "engaged, waiting for the first command", "ENGAGED")
        d_goal, a_goal = self._target
        self._delta = self._ramp(self._delta, d_goal, s.max_angle_rate_rps * dt)
        self._a = self._ramp(self._a, a_goal, s.max_jerk_mps3 * dt)
        return self._out(True, False, "ok", "ENGAGED")

    # -- helpers

    def _stop(self, reason: str) -> None:
        if not self._stopping:
            self._stopping = True
            self._fault = reason

    @staticmethod
    def _ramp(cur: float, goal: float, step: float) -> float:
        return cur + _clip(goal - cur, -step, step)

    def _out(self, enable: bool, brake: bool, reason: str, state: str) -> GateOutput:
        s = self.s
        self._delta = _clip(self._delta, -s.max_front_wheel_angle_rad, s.max_front_wheel_angle_rad)
        self._a = _clip(self._a, s.a_min_mps2, s.a_max_mps2)
        self.last = GateOutput(self._delta, self._a, enable, brake, reason, state)
        return self.last
