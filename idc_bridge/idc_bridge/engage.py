"""Who may engage the command path (functional core: no ROS).

Car mode: the car's own engage signal on the CAN bus decides. :class:`EngageArbiter` combines

* the stack's request (``/idc/engage``, std_msgs/Bool): only a request. ``True`` asks to be engaged, ``False``
  disengages at once (always safe). Anything but a ``bool`` is refused (counted, not engaged);
* the car's VEHICLE_STATUS frame: ``DriverEngage`` (the driver's engage switch) and ``DbwReady`` (the
  drive-by-wire system accepts commands). The frame must be valid and fresh (counter, checksum, timeout).

The path is engaged only on a 0 -> 1 edge of the driver's switch seen while the stack requests engagement
and the car is ready, once the switch has stayed on for ``hold_s`` (one forged or glitched frame engages
nothing); it stays engaged while all three hold. Any of them dropping disengages, and a new
edge of the driver's switch is needed: a switch that is already on at start, or when the frame comes back
after a timeout, or when the request comes (again) later, engages nothing. So a process on the ROS domain
can disengage the car but never engage it, nor clear a latched stop of the command gate.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .can_interface import CanSnapshot


@dataclass(frozen=True)
class CarEngageSignal:
    """The car's engage inputs: ``valid`` False when its status frame is missing, stale or bad (``reason``)."""

    valid: bool
    driver_engage: bool = False
    vehicle_ready: bool = False
    reason: str = "ok"


@dataclass(frozen=True)
class EngageState:
    engaged: bool
    state: str  # ENGAGED | REQUESTED (waiting for the driver) | DISENGAGED | UNAVAILABLE (no valid car status)
    reason: str
    requested: bool
    driver_engage: bool | None
    vehicle_ready: bool | None


def car_engage_signal(snap: CanSnapshot) -> CarEngageSignal:
    """The car's engage inputs from a receiver snapshot (``vehicle_ready`` True when the car does not send it)."""
    st = snap.status_of("driver_engage")
    if not st.valid:
        return CarEngageSignal(False, reason=st.reason)
    engage = snap.quantities.get("driver_engage", math.nan)
    if "vehicle_ready" in snap.quantity_message:
        ready_st = snap.status_of("vehicle_ready")
        if not ready_st.valid:
            return CarEngageSignal(False, reason=ready_st.reason)
        ready = snap.quantities.get("vehicle_ready", math.nan)
    else:
        ready = 1.0
    if not (math.isfinite(engage) and math.isfinite(ready)):
        return CarEngageSignal(False, reason="vehicle status: no value")
    return CarEngageSignal(True, engage >= 0.5, ready >= 0.5)


class EngageArbiter:
    """The engage state machine of the module doc; ``refused`` counts refused requests by kind."""

    def __init__(self, hold_s: float = 0.2) -> None:
        """``hold_s`` [s]: how long the switch must stay on after its edge before the path engages."""
        self.hold_s = hold_s
        self.requested = False
        self._prev_driver = True  # a switch already on at start is not an edge
        self._edge_at: float | None = None  # time of the pending edge
        self.engaged = False
        self.refused: Counter[str] = Counter()
        self.last_refusal: str | None = None
        self.state = EngageState(False, "UNAVAILABLE", "no vehicle status yet", False, None, None)

    def request(self, value) -> bool:
        """The stack's engage request; returns False (and counts it) when ``value`` is not a bool."""
        if not isinstance(value, (bool, np.bool_)):
            self.refused["request_type"] += 1
            self.last_refusal = f"engage request must be a bool, got {type(value).__name__} {value!r}: refused"
            self.requested = self.engaged = False
            self._edge_at = None
            return False
        self.requested = bool(value)
        if not self.requested:
            self.engaged, self._edge_at = False, None
        return True

    def update(self, car: CarEngageSignal, now: float) -> EngageState:
        """The engage state at ``now`` [s] (any monotonic clock) given the car's signal."""
        if not car.valid:
            self.engaged, self._prev_driver, self._edge_at = False, True, None
            self.state = EngageState(
                False, "UNAVAILABLE", f"vehicle status invalid: {car.reason}", self.requested, None, None
            )
            return self.state
        if car.driver_engage and not self._prev_driver:
            self._edge_at = now
        self._prev_driver = car.driver_engage
        if not car.vehicle_ready:
            self.engaged, self._edge_at = False, None
            self._prev_driver = True  # after the car is ready again a new edge is needed
            state, reason = "DISENGAGED", "vehicle not ready (drive-by-wire fault or driver override)"
        elif not car.driver_engage:
            self.engaged, self._edge_at = False, None
            state, reason = (
                ("REQUESTED", "requested: waiting for the driver's engage switch")
                if self.requested
                else ("DISENGAGED", "driver engage switch off")
            )
        elif not self.requested:
            self.engaged, self._edge_at = False, None
            state, reason = (
                "DISENGAGED",
                (
                    "driver switch on, but the stack has not requested engagement "
                    "(/idc/engage): switch off and on again after the request"
                ),
            )
        elif self.engaged or (self._edge_at is not None and now - self._edge_at >= self.hold_s):
            self.engaged = True
            state, reason = "ENGAGED", "engaged by the driver's engage switch"
        elif self._edge_at is not None:
            state, reason = "REQUESTED", f"driver switch on: engaging after {self.hold_s:.2f} s on"
        else:
            state, reason = "REQUESTED", "requested: switch the driver's engage switch off and on to engage"
        self.state = EngageState(self.engaged, state, reason, self.requested, car.driver_engage, car.vehicle_ready)
        return self.state
