"""The simulation's lock-step episode loop (functional core: no ROS).

One step of ``dt_ns`` at simulation time t (see :class:`LockStepLoop`):

1. publish the inputs stamped t (the ego state when the estimate is valid, the traffic, the lights), wait
   ``inputs_lead_s``, then tick the clock to t;
2. wait (wall clock, at most ``command_wait_s``) for a command stamped at or after t; one stamped before t (a
   late answer to an earlier tick) is never applied;
3. pass it, or None when none came in time, through the command gate and hand the gate's output to the car:
   without commands the gate brakes once its ``command_timeout_s`` of simulation time has passed;
4. read the car's state at t + dt (no answer in time ends the episode with an error), move the ego in the
   world, step the world and judge the step;
5. the episode ends with the world's outcome (collision, off road, red light, passed) or after ``max_steps``
   steps (``timeout``).

The I/O is passed in: :class:`Io` (the ROS side: readers matched, inputs, clock tick), :class:`Car` (the CAN
side: frames out, fused state in) and :class:`World` (the traffic simulation and the episode judge). Commands
reach the loop through its :class:`CommandMailbox`, from any thread.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from idc_planning.settings import setting

from .command_gate import CommandGate, GateOutput
from .fusion import EgoEstimate


@dataclass(frozen=True)
class LockStepSettings:
    max_steps: int = setting(600, ge=1, doc="episode limit [steps]; the episode then ends as timeout")
    command_wait_s: float = setting(
        2.0, ge=0.0, le=600.0, doc="wall time to wait for the command of a tick [s]; then the gate has none"
    )
    inputs_lead_s: float = setting(
        0.002,
        ge=0.0,
        le=1.0,
        doc=(
            "wall time from publishing a step's inputs to its clock tick [s]: the tracker's timer fires on the tick "
            "and uses the inputs it has; it reads them best effort, so there is no acknowledgement to wait for"
        ),
    )


@dataclass(frozen=True)
class Command:
    """A command from the tracker: its header stamp [ns] and its first (front-wheel angle [rad],
    acceleration [m/s^2])."""

    stamp_ns: int
    delta: float
    a: float


@dataclass(frozen=True)
class StepRecord:
    """One lock-step step: its time t [ns], the command applied (None: none in time), the wall time from the
    tick to that command [ms] and what the gate sent."""

    t_ns: int
    command: Command | None
    latency_ms: float | None
    gate: GateOutput


class CommandMailbox:
    """The latest command, from the subscription's thread to the loop's."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._latest: Command | None = None
        self._closed = False

    def put(self, stamp_ns: int, command: np.ndarray) -> None:
        """Keep ``command`` ([delta, a, ...] of the sequence's first step) stamped ``stamp_ns`` [ns]."""
        with self._cond:
            self._latest = Command(int(stamp_ns), float(command[0]), float(command[1]))
            self._cond.notify_all()

    def close(self) -> None:
        """Wake every waiter for good (the node is shutting down)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def wait_for(self, t_ns: int, timeout_s: float) -> Command | None:
        """The latest command stamped at or after ``t_ns``, waiting at most ``timeout_s`` (wall clock) for one;
        None when none came (or the mailbox was closed)."""

        def ready() -> bool:
            return self._closed or (self._latest is not None and self._latest.stamp_ns >= t_ns)

        with self._cond:
            self._cond.wait_for(ready, timeout=timeout_s)
            c = self._latest
            return c if c is not None and c.stamp_ns >= t_ns and not self._closed else None


class Io(Protocol):
    """The loop's outputs to the other nodes."""

    def await_readers(self) -> None:
        """Return once the readers of the inputs can receive the first step (or after a bounded wait)."""

    def publish_inputs(self, t_ns: int, ego: np.ndarray | None) -> None:
        """Publish the step's inputs stamped ``t_ns``: the ego state (None: no valid estimate), traffic, lights."""

    def tick(self, t_ns: int) -> None:
        """Advance the clock the other nodes run on to ``t_ns``."""


class Car(Protocol):
    """The car (simulated, over CAN)."""

    def send(self, t_ns: int, out: GateOutput | None) -> None:
        """Send the gate's output at ``t_ns``; None (the start) sends only what makes the car answer."""

    def state(self, t_ns: int) -> EgoEstimate | None:
        """The car's fused state at ``t_ns`` once its frames arrived; None when it did not answer in time."""


class World(Protocol):
    """The traffic simulation with the ego in it, and the episode's judge."""

    def enter(self, ego: np.ndarray) -> None:
        """Put the ego into the traffic at ``ego`` and step once."""

    def step(self, ego_before: np.ndarray, ego_after: np.ndarray | None) -> str | None:
        """Move the ego from ``ego_before`` to ``ego_after`` (None: it stays where the world has it), step,
        and judge: the outcome, or None while the episode goes on."""

    def events(self) -> int:
        """How many events the simulation reported so far (teleports, its own collisions)."""


class LockStepLoop:
    """The simulation's episode: :meth:`run` steps it to its end and returns the episode's result.

    ``engaged`` says (any time) whether the command path is engaged; the gate engages on its rising edge.
    While it runs, ``t_ns`` (the step in progress), ``estimate`` (the latest car state) and ``got_command``
    (whether the last step had its command) say where it is; ``records`` holds one :class:`StepRecord` per step.
    """

    def __init__(
        self,
        settings: LockStepSettings,
        dt_ns: int,
        gate: CommandGate,
        io: Io,
        car: Car,
        world: World,
        engaged: Callable[[], bool],
    ) -> None:
        if dt_ns <= 0:
            raise ValueError(f"lock-step: the step must be positive, got {dt_ns} ns")
        self.settings, self.dt_ns, self.gate = settings, int(dt_ns), gate
        self.io, self.car, self.world, self.engaged = io, car, world, engaged
        self.commands = CommandMailbox()
        self.t_ns = 0
        self.estimate: EgoEstimate | None = None
        self.got_command = False
        self.records: list[StepRecord] = []

    def stop(self) -> None:
        """End :meth:`run` at its next step (a waiting step returns at once)."""
        self.commands.close()

    def run(self) -> dict | None:
        """The episode from the car's first state to its outcome: ``{"outcome", "steps", "time_s",
        "sumo_events", "command_latency_ms"}``; None when stopped before its end.

        Raises:
            RuntimeError: the car did not answer, or its first state is invalid.
        """
        self.car.send(0, None)
        est = self.estimate = self.car.state(0)
        if est is None:
            raise RuntimeError("no frames from the car (is vehicle_sim on the same CAN channel?)")
        if not est.valid:
            raise RuntimeError(f"initial ego state invalid: {est.reason}")
        ego = est.state
        self.world.enter(ego)
        self.io.await_readers()
        engaged_once = False
        while not self.commands.closed:
            t_ns = self.t_ns
            self.io.publish_inputs(t_ns, ego if est.valid else None)
            time.sleep(self.settings.inputs_lead_s)  # inputs before the tick that makes the tracker use them
            self.io.tick(t_ns)
            ticked = time.perf_counter()
            cmd = self.commands.wait_for(t_ns, self.settings.command_wait_s)
            latency = None if cmd is None else (time.perf_counter() - ticked) * 1e3
            t = t_ns * 1e-9
            engaged = self.engaged()
            if not engaged_once and engaged:  # the gate engages on a rising edge
                self.gate.update(t, None, False)
                engaged_once = True
            out = self.gate.update(
                t,
                None if cmd is None else (cmd.delta, cmd.a),
                engaged,
                stamp=None if cmd is None else cmd.stamp_ns * 1e-9,
            )
            self.car.send(t_ns, out)
            self.records.append(StepRecord(t_ns, cmd, latency, out))
            t_next = t_ns + self.dt_ns
            answer = self.car.state(t_next)
            if answer is None:
                raise RuntimeError("the car stopped answering")
            est = self.estimate = answer
            self.t_ns, self.got_command = t_next, cmd is not None
            before = ego
            if est.valid:
                ego = est.state
            outcome = self.world.step(before, ego if est.valid else None)
            steps = len(self.records)
            if outcome is None and steps >= self.settings.max_steps:
                outcome = "timeout"
            if outcome is not None:
                return {
                    "outcome": outcome,
                    "steps": steps,
                    "time_s": steps * self.dt_ns * 1e-9,
                    "sumo_events": self.world.events(),
                    "command_latency_ms": [round(r.latency_ms, 4) for r in self.records if r.latency_ms is not None],
                }
        return None
