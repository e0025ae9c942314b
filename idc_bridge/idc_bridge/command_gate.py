"""The command gate: the last line before the CAN bus (functional core: no ROS).

:meth:`CommandGate.update` is called at the CONTROL_CMD rate with the command received since the previous
call (or None) and the engage switch, and returns what goes on the bus. Guarantees, for ANY input sequence
(NaN/inf, huge values, time going backwards or jumping), checked by property tests:

* every output is finite, ``|delta| <= max_front_wheel_angle_rad``, ``a_min <= a <= a_max``;
* while the output is enabled, between consecutive outputs ``|delta_k - delta_k-1| <= max_angle_rate * dt``
  and ``|a_k - a_k-1| <= max_jerk * dt``, with ``dt = clip(now_k - t_k-1, 0, max_step_s)`` (``t`` = the last
  finite ``now``), except while stopping for a broken ``now`` (below), where ``dt >= fault_step_s``. A jump
  forward allows at most one ``max_step_s`` worth of change.

Inputs are checked, and every refusal is counted by kind in ``refused`` (``last_refusal`` says why):

* ``engaged`` must be a ``bool`` (numpy's included): anything else (the string ``"false"``, 1, None) is
  refused and counts as NOT engaged;
* ``now``, ``clock``, the command, its ``stamp`` and the measured angle must be real numbers: anything else (the
  string ``"12.5"``, a bool, a list) counts as non-finite, never as the number it spells;
* a command's ``stamp`` (its header stamp [s], when given) is compared with the clock it refers to (``clock``
  when given, else ``now``): older than ``max_command_age_s`` or ahead by more than ``max_command_lead_s``,
  or non-finite, and the command is refused (dropped: the command timeout then stops the car);
* the clocks: ``now`` going backwards, or not advancing for ``max_frozen_updates`` updates in a row, is a
  time fault; so is ``clock`` (the node clock the stamps refer to, read together with ``now``) going
  backwards, not advancing while ``now`` advances ``clock_freeze_s``, or jumping ``max_clock_jump_s`` ahead
  of ``now``. A time fault while engaged stops the gate (STOPPING, latched as any stop, with the reason).

States (``GateOutput.state``, also the HEARTBEAT ``State`` code):

* ``DISENGAGED`` (1): ``enable = False``, ``brake_request = False``, ``a = 0``; ``delta`` follows the
  measured front-wheel angle when given (so engaging is bumpless), else holds. The car ignores the command.
  With ``start_disengaged`` the gate also stays here after start until it sees ``engaged`` go from False to
  True, so a latched "engaged" from an earlier session does not engage the car.
* ``ENGAGED`` (2): the command, clipped to the limits, approached at the rate limits.
* ``STOPPING`` (3): no command for ``command_timeout_s``, a non-finite command or a time fault:
  ``enable = True``, ``brake_request = True``, steering held, acceleration ramped (at the jerk limit) to
  ``min(last output, -brake_decel_mps2)`` (it never brakes less than it already did). With ``latch_stop``
  it stays there until the driver disengages (``engaged`` False), then a new engage edge is needed; else a
  fresh valid command resumes control.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from numbers import Real

import numpy as np

from idc_planning.settings import setting
from idc_planning.stamps import stamp_problem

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
    max_command_age_s: float = setting(
        0.3, gt=0.0, le=5.0, doc="a command stamped longer ago than this on the gate's clock is refused [s]"
    )
    max_command_lead_s: float = setting(
        0.1, ge=0.0, le=1.0, doc="a command stamped further ahead than this is refused [s]"
    )
    clock_freeze_s: float = setting(
        0.1, gt=0.0, le=5.0, doc="the node clock not advancing while the gate's time does this long: fault [s]"
    )
    max_clock_jump_s: float = setting(
        0.5, gt=0.0, le=60.0, doc="the node clock jumping this much ahead of the gate's time: fault [s]"
    )
    max_frozen_updates: int = setting(
        5, ge=2, le=1000, doc="updates in a row with the same 'now': its clock is frozen (fault)"
    )
    fault_step_s: float = setting(
        0.02, gt=0.0, le=0.1, doc="time step per update of the brake ramp after a fault of 'now' [s]"
    )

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
    """Whether every value is a finite real number: a string such as ``"12.5"`` or a bool is not one (they are
    malformed input, never read as numbers)."""
    try:
        return all(isinstance(x, Real) and not isinstance(x, (bool, np.bool_)) and math.isfinite(x) for x in v)
    except (TypeError, ValueError, OverflowError):
        return False


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def read_clock_pair(
    steady: Callable[[], float], node: Callable[[], float], max_spread_s: float = 0.005, tries: int = 3
) -> tuple[float, float]:
    """``(steady, node)`` [s]: the two clocks read together, for the gate's ``now`` and ``clock``.

    The node clock is read between two readings of the steady clock; a pair whose readings lie more than
    ``max_spread_s`` apart (the thread waited for the GIL or was preempted) is read again, up to ``tries``
    times, and the tightest pair is kept, with the steady time at the middle. Reading them apart would let
    such a wait read to the gate as the node clock jumping ahead of ``now``."""
    best: tuple[float, float, float] | None = None
    for _ in range(max(1, tries)):
        t0 = steady()
        clock = node()
        t1 = steady()
        spread = t1 - t0
        if best is None or spread < best[0]:
            best = (spread, 0.5 * (t0 + t1), clock)
        if spread <= max_spread_s:
            break
    assert best is not None
    return best[1], best[2]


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
        self._same_now = 0  # updates in a row whose ``now`` did not advance
        self._clock: float | None = None  # last node-clock reading
        self._clock_idle = 0.0  # time of ``now`` since the node clock last advanced [s]
        self._now_fault = False  # the current stop is for a broken ``now``
        self._fault_kind: str | None = None  # time fault of the previous update
        self.refused: Counter[str] = Counter()
        self.last_refusal: str | None = None
        self.last: GateOutput | None = None

    def _refuse(self, kind: str, reason: str) -> None:
        self.refused[kind] += 1
        self.last_refusal = reason

    def _time_fault(self, now: float, clock: float | None) -> tuple[str, str] | None:
        """Check ``now`` (finite) and the node clock against the previous update; (kind, reason) of a fault,
        the reason starting with "gate clock" for a fault of ``now``."""
        s = self.s
        fault = None
        if self._t is not None:
            if now < self._t:
                fault = ("clock_backwards", f"gate clock ran backwards by {self._t - now:.3f} s")
                self._same_now = 0
            elif now == self._t:
                self._same_now += 1
                if self._same_now >= s.max_frozen_updates - 1:
                    fault = ("clock_frozen", f"gate clock frozen at {now:.3f} s for {self._same_now + 1} updates")
            else:
                self._same_now = 0
        if clock is None:
            return fault
        if not _finite(clock):
            return fault or ("clock_nonfinite", f"node clock is not finite ({clock!r})")
        clock = float(clock)
        if self._clock is not None and self._t is not None and fault is None:
            d_clock, d_now = clock - self._clock, max(0.0, now - self._t)
            if d_clock < 0.0:
                fault = ("clock_backwards", f"node clock ran backwards by {-d_clock:.3f} s")
            elif d_clock == 0.0:
                self._clock_idle += d_now
                if self._clock_idle >= s.clock_freeze_s:
                    fault = ("clock_frozen", f"node clock frozen at {clock:.3f} s for {self._clock_idle:.3f} s")
            elif d_clock - d_now > s.max_clock_jump_s:
                fault = ("clock_jump", f"node clock jumped {d_clock - d_now:.3f} s ahead")
            if d_clock != 0.0:
                self._clock_idle = 0.0
        self._clock = clock
        return fault

    def _check_stamp(self, stamp, ref: float) -> bool:
        s = self.s
        if not _finite(stamp):
            self._refuse("bad_stamp", f"command stamp {stamp!r} is not a finite time")
            return False
        stamp_ns, ref_ns = round(float(stamp) * 1e9), round(ref * 1e9)
        problem = stamp_problem("command", stamp_ns, ref_ns, s.max_command_age_s, s.max_command_lead_s)
        if problem is not None:
            self._refuse("future_stamp" if stamp_ns > ref_ns else "stale_stamp", problem)
            return False
        return True

    def update(
        self,
        now: float,
        command: tuple[float, float] | None,
        engaged: bool,
        measured_delta: float | None = None,
        *,
        stamp: float | None = None,
        clock: float | None = None,
    ) -> GateOutput:
        """One gate cycle at ``now`` [s] (the gate's own time base: monotonic on the car, simulation time in
        lock-step); ``stamp`` [s]: the command's header stamp; ``clock`` [s]: the node clock the stamps refer
        to, read together with ``now`` (None: ``now`` is that clock)."""
        s = self.s
        clock_ok = _finite(now)
        fault = None
        if clock_ok:
            now = float(now)
            fault = self._time_fault(now, clock)
            dt = 0.0 if self._t is None else _clip(now - self._t, 0.0, s.max_step_s)
            if self._cmd_time is not None and now < self._cmd_time:
                self._cmd_time = now  # clock went backwards: re-anchor (the time fault stops an engaged gate)
            self._t = now
        else:
            dt = 0.0
        if fault is not None and fault[0] != self._fault_kind:  # counted once per fault, not per update
            self._refuse(*fault)
        self._fault_kind = None if fault is None else fault[0]
        if isinstance(engaged, (bool, np.bool_)):
            engaged = bool(engaged)
        else:
            self._refuse("engage_type", f"engage must be a bool, got {type(engaged).__name__} {engaged!r}: not engaged")
            engaged = False
        if engaged and not self._prev_engaged:
            self._armed = True
        self._prev_engaged = engaged
        if command is not None and stamp is not None and clock_ok:
            ref = clock if clock is not None and _finite(clock) else now
            if not self._check_stamp(stamp, float(ref)):
                command = None

        # the new command
        if command is not None:
            try:
                d, a = command
            except (TypeError, ValueError):
                d, a = math.nan, math.nan
            if _finite(d, a) and clock_ok:
                self._target = (
                    _clip(float(d), -s.max_front_wheel_angle_rad, s.max_front_wheel_angle_rad),
                    _clip(float(a), s.a_min_mps2, s.a_max_mps2),
                )
                self._cmd_time = now
                if not s.latch_stop and self._stopping and fault is None:
                    self._stopping = self._now_fault = False
            elif engaged and self._armed:
                self._stop("non-finite command" if clock_ok else "non-finite clock")
        if not clock_ok and engaged and self._armed:
            self._stop("non-finite clock")
            self._now_fault = True
        if fault is not None and engaged and self._armed:
            self._stop(fault[1])
            self._now_fault = self._now_fault or fault[1].startswith("gate clock")

        if not engaged or not self._armed:
            self._stopping = False
            self._now_fault = False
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
                self._stop(
                    f"command timeout ({now - self._cmd_time:.3f} s > {s.command_timeout_s} s)"
                    if self._target is not None
                    else "no command since engage"
                )
        if self._stopping:
            a_goal = min(self._a, -s.brake_decel_mps2)
            step = max(dt, s.fault_step_s) if self._now_fault else dt  # a broken clock still brakes
            self._a = self._ramp(self._a, a_goal, s.max_jerk_mps3 * step)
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
