"""ROS 2 node ``vehicle_sim``: a simulated car on the CAN bus, for running the whole stack without a car.

It takes CONTROL_CMD frames, integrates the ego model (:class:`SimulatedCar`, the same ``ego_step`` as
training and the tracker) and answers with its VEHICLE_STATE and RTK frames, all through the DBC.
In lock-step simulation one CONTROL_CMD frame advances the car by ``step_length_s`` and a HEARTBEAT frame
before the first command asks for the initial state; the bridge drives both.

python-can's ``virtual`` interface connects buses of one process only: the closed loop runs the nodes in
one process (``python -m idc_bridge.closed_loop``); across processes use a ``socketcan`` vcan channel.
"""

from __future__ import annotations

import threading

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.ros_params import declare_settings, read_settings
from idc_planning.scenario import load_scenario
from idc_planning.spin_node import run_node

from .can_interface import CanBusSettings, CanMapping, VehicleCanCodec, create_bus
from .vehicle_sim import SimSettings, SimulatedCar


class VehicleSimNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("vehicle_sim", **kwargs)
        d = self.declare_parameter
        d("scenario_file", DEFAULT_SCENARIO, ParameterDescriptor(description="scenario YAML (path or name)"))
        d("task", "left", ParameterDescriptor(description="the car starts on this task's entry lane"))
        d("start_before_stop_m", 25.0, ParameterDescriptor(description="start distance before the stop line [m]"))
        d("start_speed_mps", 5.0, ParameterDescriptor(description="start speed [m/s]"))
        d("step_length_s", 0.1, ParameterDescriptor(description="lock-step: time one CONTROL_CMD advances [s]"))
        for prefix, cls in (("can.", CanBusSettings), ("mapping.", CanMapping), ("sim.", SimSettings)):
            declare_settings(self, cls, prefix)
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        scenario = load_scenario(resolve_config(p("scenario_file")))
        lane = scenario.lanes[scenario.task(p("task")).entry_lane]
        xy = lane.end - lane.direction * p("start_before_stop_m")
        start = np.array([xy[0], xy[1], p("start_speed_mps"), 0.0, lane.heading, 0.0])
        mapping = read_settings(self, CanMapping, "mapping.")
        self.codec = VehicleCanCodec(mapping, resolve_config(mapping.dbc_file))
        self.car = SimulatedCar(
            self.codec, scenario.spec.geodetic_origin, settings=read_settings(self, SimSettings, "sim."), state=start
        )
        self.bus = create_bus(read_settings(self, CanBusSettings, "can."))
        self.dt = p("step_length_s")
        self.t = 0.0
        self._cmd_id = self.codec.db.get_message_by_name(self.codec.command_messages[0]).frame_id
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="vehicle-sim")
        self._thread.start()
        self.get_logger().info(f"vehicle_sim: start {start.round(2).tolist()} on {p('task')}'s entry lane")

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                f = self.bus.recv(timeout=0.05)
            except Exception as exc:  # noqa: BLE001 - a bus error must not end the simulated car
                self.get_logger().warning(f"CAN receive failed: {exc}")
                continue
            if f is None:
                continue
            self.car.receive(f, self.t)
            if f.arbitration_id == self._cmd_id:
                self.car.step(self.dt, self.car.command(self.t))
                self.t += self.dt
            elif f.arbitration_id != self._cmd_id and self.t > 0.0:
                continue  # heartbeats after the start need no answer
            for frame in self.car.frames(self.t):
                self.bus.send(frame)

    @property
    def state(self) -> np.ndarray:
        return self.car.state.copy()

    def destroy_node(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.bus.shutdown()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(VehicleSimNode, "vehicle_sim", args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
