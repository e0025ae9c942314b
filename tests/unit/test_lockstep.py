"""The lock-step episode loop without ROS: a real command gate, the loop's I/O as small harnesses (a car on a
straight lane that integrates what the gate sends, a world that ends the episode past a line, a "tracker" that
answers each clock tick through the loop's mailbox)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from idc_bridge.command_gate import CommandGate, GateOutput
from idc_bridge.fusion import EgoEstimate
from idc_bridge.lockstep import CommandMailbox, LockStepLoop, LockStepSettings
from idc_planning.settings import SettingsError, from_mapping

DT_NS = 100_000_000  # 0.1 s


class Car:
    """A car on the x axis: an enabled gate output accelerates it (speed never below 0) over the next step;
    it stops answering after ``answers`` states."""

    def __init__(self, v0: float = 5.0, answers: int | None = None) -> None:
        self.x = np.array([0.0, 0.0, v0, 0.0, 0.0, 0.0])
        self.sent: list[tuple[int, GateOutput | None]] = []
        self.answers = answers

    def send(self, t_ns: int, out: GateOutput | None) -> None:
        self.sent.append((t_ns, out))
        if out is not None and out.enable:
            dt = DT_NS * 1e-9
            v = max(0.0, self.x[2] + out.a * dt)
            self.x[0] += 0.5 * (self.x[2] + v) * dt
            self.x[2] = v

    def state(self, t_ns: int) -> EgoEstimate | None:
        if self.answers is not None:
            if self.answers == 0:
                return None
            self.answers -= 1
        return EgoEstimate(self.x.copy(), t_ns * 1e-9, True, "ok")


class World:
    """Passed once the ego is beyond ``end_x`` [m]."""

    def __init__(self, end_x: float = np.inf) -> None:
        self.end_x = end_x
        self.entered: np.ndarray | None = None
        self.steps: list[tuple[np.ndarray, np.ndarray | None]] = []

    def enter(self, ego: np.ndarray) -> None:
        self.entered = ego.copy()

    def step(self, ego_before: np.ndarray, ego_after: np.ndarray | None) -> str | None:
        self.steps.append((ego_before.copy(), None if ego_after is None else ego_after.copy()))
        return "passed" if ego_after is not None and ego_after[0] > self.end_x else None

    def events(self) -> int:
        return 0


class Io:
    """Records inputs and ticks in order; ``tracker(t_ns)`` answers each tick (into the loop's mailbox)."""

    def __init__(self) -> None:
        self.log: list[tuple[str, int]] = []
        self.tracker = None

    def await_readers(self) -> None:
        self.log.append(("readers", -1))

    def publish_inputs(self, t_ns: int, ego: np.ndarray | None) -> None:
        self.log.append(("inputs", t_ns))

    def tick(self, t_ns: int) -> None:
        self.log.append(("tick", t_ns))
        if self.tracker is not None:
            self.tracker(t_ns)


def make(max_steps: int = 600, command_wait_s: float = 0.01, car: Car | None = None, world: World | None = None):
    io, car, world = Io(), car or Car(), world or World()
    settings = LockStepSettings(max_steps=max_steps, command_wait_s=command_wait_s, inputs_lead_s=0.0)
    loop = LockStepLoop(settings, DT_NS, CommandGate(), io, car, world, engaged=lambda: True)
    return loop, io, car, world


def answer(loop: LockStepLoop, a: float):
    """A tracker that answers every tick at once with (0, ``a``) stamped at the tick."""
    return lambda t_ns: loop.commands.put(t_ns, np.array([0.0, a]))


def test_episode_ends_with_the_outcome_of_the_world_and_every_tick_has_its_command():
    loop, io, car, world = make(world=World(end_x=6.0))
    io.tracker = answer(loop, 1.0)
    result = loop.run()
    assert result["outcome"] == "passed"
    n = result["steps"]
    assert n == len(loop.records) == len(world.steps) and 1 < n < 20
    assert result["time_s"] == pytest.approx(n * 0.1)
    assert len(result["command_latency_ms"]) == n
    # the readers before the first step; then per step its inputs, then its tick, at t = 0, dt, 2 dt, ...
    assert io.log[0] == ("readers", -1)
    assert io.log[1:] == [(kind, k * DT_NS) for k in range(n) for kind in ("inputs", "tick")]
    assert [r.command.stamp_ns for r in loop.records] == [k * DT_NS for k in range(n)]
    assert all(r.gate.state == "ENGAGED" and r.gate.enable for r in loop.records)
    assert loop.t_ns == n * DT_NS and loop.got_command
    # the car got a start frame (None: heartbeat only), then one gate output per step
    assert car.sent[0] == (0, None) and [t for t, _ in car.sent[1:]] == [k * DT_NS for k in range(n)]
    assert [out for _, out in car.sent[1:]] == [r.gate for r in loop.records]
    np.testing.assert_allclose(world.entered, [0.0, 0.0, 5.0, 0.0, 0.0, 0.0])


def test_episode_times_out_after_max_steps():
    loop, io, _, world = make(max_steps=4)
    io.tracker = answer(loop, 0.0)
    result = loop.run()
    assert result["outcome"] == "timeout" and result["steps"] == 4 and len(world.steps) == 4


def test_the_gate_engages_on_the_first_tick_engaged_and_not_before():
    """The gate starts disengaged and engages on a rising edge; the loop gives it that edge the first time
    ``engaged`` says True, here from the fourth tick on."""
    loop, io, _, world = make(max_steps=6)
    loop.engaged = lambda: loop.t_ns >= 3 * DT_NS
    io.tracker = answer(loop, 1.0)
    loop.run()
    assert [r.gate.state for r in loop.records] == ["DISENGAGED"] * 3 + ["ENGAGED"] * 3
    assert not any(r.gate.enable for r in loop.records[:3]) and all(r.gate.enable for r in loop.records[3:])
    # the harness car moves only on an enabled output
    assert [after[0] > 0 for _, after in world.steps] == [False] * 3 + [True] * 3


def test_missing_commands_hold_then_brake_through_the_gate():
    """The tracker answers 3 ticks, then falls silent: the loop waits ``command_wait_s`` per tick and goes on
    without a command; the gate holds until its command timeout (0.3 s of simulation time), then brakes."""
    loop, io, car, _ = make(max_steps=12)
    answered = []

    def tracker(t_ns):
        if len(answered) < 3:
            answered.append(t_ns)
            loop.commands.put(t_ns, np.array([0.0, 0.5]))

    io.tracker = tracker
    result = loop.run()
    assert result["outcome"] == "timeout" and result["steps"] == 12
    assert [r.command is not None for r in loop.records] == [True] * 3 + [False] * 9
    assert len(result["command_latency_ms"]) == 3
    assert not loop.got_command
    after = loop.records[3:]
    stopping = [r for r in after if r.gate.state == "STOPPING"]
    assert stopping and after[0].gate.state == "ENGAGED"
    assert all(r.gate.brake_request and r.gate.enable and r.gate.a < 0 for r in stopping[1:])
    assert "command" in stopping[0].gate.reason
    assert car.x[2] < 5.0  # it slowed down


def test_a_late_command_for_an_earlier_tick_is_not_applied():
    """At the fourth tick the tracker answers the third one (stamped a step earlier), with a hard brake: the
    loop does not take it, and the gate keeps approaching the last command of this episode's ticks."""
    loop, io, _, _ = make(max_steps=5)

    def tracker(t_ns):
        if t_ns == 3 * DT_NS:
            loop.commands.put(t_ns - DT_NS, np.array([0.0, -3.0]))
        else:
            loop.commands.put(t_ns, np.array([0.0, 1.0]))

    io.tracker = tracker
    loop.run()
    late = loop.records[3]
    assert late.command is None and late.latency_ms is None
    assert late.gate.a >= loop.records[2].gate.a > 0  # no step towards -3
    assert loop.records[4].command.a == 1.0


def test_the_car_not_answering_ends_the_episode_with_an_error():
    loop, io, _, _ = make(car=Car(answers=3))
    io.tracker = answer(loop, 0.0)
    with pytest.raises(RuntimeError, match="the car stopped answering"):
        loop.run()
    assert len(loop.records) == 3  # the start's answer, then two steps answered; the third step was not
    loop, _, _, _ = make(car=Car(answers=0))
    with pytest.raises(RuntimeError, match="no frames from the car"):
        loop.run()


def test_an_invalid_first_state_is_refused():
    class Blind(Car):
        def state(self, t_ns):
            return EgoEstimate(np.full(6, np.nan), 0.0, False, "RTK_LATITUDE: never received")

    loop, _, _, world = make(car=Blind())
    with pytest.raises(RuntimeError, match="initial ego state invalid: RTK_LATITUDE: never received"):
        loop.run()
    assert world.entered is None


def test_stop_ends_the_loop_without_a_result():
    loop, io, _, _ = make()
    io.tracker = lambda t_ns: loop.stop() if t_ns == 2 * DT_NS else answer(loop, 0.0)(t_ns)
    assert loop.run() is None
    assert len(loop.records) == 3 and loop.records[2].command is None


def test_mailbox_takes_the_latest_command_at_or_after_the_tick_from_another_thread():
    box = CommandMailbox()
    box.put(5, np.array([0.1, 0.2]))
    assert box.wait_for(6, 0.0) is None  # older than the tick
    c = box.wait_for(5, 0.0)
    assert (c.stamp_ns, c.delta, c.a) == (5, 0.1, 0.2)
    box.put(9, np.array([0.3, 0.4, 7.0]))  # stamped after the tick (a clock ahead): taken
    assert box.wait_for(6, 0.0).stamp_ns == 9
    # a command arriving while the loop waits wakes it (the wait's bound is generous: it ends on the put)
    threading.Timer(0.01, box.put, (20, np.array([0.0, 1.0]))).start()
    assert box.wait_for(20, 30.0).stamp_ns == 20
    box.close()
    assert box.closed and box.wait_for(20, 30.0) is None


def test_settings_are_validated_and_the_step_must_be_positive():
    assert from_mapping(LockStepSettings, {"max_steps": 10}).max_steps == 10
    with pytest.raises(SettingsError, match="max_steps"):
        from_mapping(LockStepSettings, {"max_steps": 0})
    with pytest.raises(SettingsError, match="command_wait_s"):
        from_mapping(LockStepSettings, {"command_wait_s": -1.0})
    with pytest.raises(ValueError, match="the step must be positive"):
        LockStepLoop(LockStepSettings(), 0, CommandGate(), Io(), Car(), World(), engaged=lambda: True)
