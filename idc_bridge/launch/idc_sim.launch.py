"""Launch the IDC stack in simulation: the car's nodes, vehicle_sim as the car, SUMO traffic, lock-step.

    ros2 launch idc_bridge idc_sim.launch.py task:=left

The same processes as ``python -m idc_bridge.closed_loop`` (:func:`idc_bridge.closed_loop.sim_nodes`):
planner, tracker, vehicle_sim and bridge (``mode: simulation``, publishing ``/clock``; the others use sim
time), plus the recorder (``record:=true``, into ``record_dir``) and, with ``viz:=true``, the viz node for
RViz and Foxglove (``foxglove:=true``: its WebSocket server on 127.0.0.1). The bridge starts ``bridge_delay_s``
after the others (its first step needs the simulated car on the bus and the tracker up).

The CAN bus between bridge and vehicle_sim: ``can_interface:=socketcand`` (default) starts a
:mod:`idc_bridge.can_hub` on 127.0.0.1:``can_port``; ``can_interface:=socketcan can_channel:=vcan0`` uses a
kernel vcan (``ip link add dev vcan0 type vcan && ip link set vcan0 up``). ``params_file`` (optional) is
applied to every node after its shipped file: give its sections per node (``tracker:`` / ``/**/tracker:``),
a key a node does not declare makes that node refuse to start.
"""

import json
import sys

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction, TimerAction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = (
    ("namespace", "", "namespace of every node (topics under /<namespace>/idc/...)"),
    ("params_file", "", "extra ROS parameter file for every node, after its shipped one ('' = none)"),
    ("task", "left", "left, straight or right"),
    (
        "can_interface",
        "socketcand",
        "python-can interface between bridge and vehicle_sim: socketcand (a CAN hub on "
        "this host, started here) or socketcan (a vcan channel)",
    ),
    ("can_channel", "vcan_idc", "CAN channel (socketcan: a vcan device)"),
    ("can_port", "29536", "socketcand: the CAN hub's TCP port on 127.0.0.1"),
    ("seed", "7", "SUMO seed"),
    ("max_steps", "600", "episode limit [steps of 0.1 s]"),
    ("bridge_delay_s", "5.0", "start the bridge this long after the other nodes [s]"),
    ("record", "true", "record the drive (MCAP + CAN log) with the recorder node"),
    ("record_dir", "recordings", "folder the recordings go into"),
    ("viz", "false", "start the viz node: markers for RViz and Foxglove (docs/VISUALIZATION.md)"),
    ("foxglove", "false", "with viz: its Foxglove WebSocket server on 127.0.0.1:8765"),
)


def _actions(context):
    from idc_bridge.can_hub import LOOPBACK
    from idc_bridge.closed_loop import SINGLE_THREADED_MATH, sim_nodes
    from idc_planning.resources import resolve_config

    arg = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
    specs = sim_nodes(
        task=arg["task"],
        seed=int(arg["seed"]),
        max_steps=int(arg["max_steps"]),
        can_interface=arg["can_interface"],
        can_channel=arg["can_channel"],
    )
    env, actions = dict(SINGLE_THREADED_MATH), []
    if arg["can_interface"] == "socketcand":
        env["CAN_CONFIG"] = json.dumps({"host": LOOPBACK, "port": int(arg["can_port"]), "tcp_tune": True})
        actions.append(
            ExecuteProcess(
                cmd=[sys.executable, "-m", "idc_bridge.can_hub", "--port", arg["can_port"]],
                name="can_hub",
                output="screen",
            )
        )
    extra = [arg["params_file"]] if arg["params_file"] else []
    nodes = [
        Node(
            package=s.package,
            executable=s.executable,
            name=s.name,
            namespace=arg["namespace"],
            parameters=[str(resolve_config(s.params_file)), s.overrides, *extra],
            additional_env=env,
            output="screen",
        )
        for s in specs
    ]
    if arg["record"].lower() in ("true", "1", "yes"):
        nodes.insert(
            0,
            Node(
                package="idc_bridge",
                executable="recorder",
                name="recorder",
                namespace=arg["namespace"],
                parameters=[
                    {
                        "output_dir": arg["record_dir"],
                        "can.interface": arg["can_interface"],
                        "can.channel": arg["can_channel"],
                    }
                ],
                additional_env=env,
                output="screen",
            ),
        )
    if arg["viz"].lower() in ("true", "1", "yes"):
        nodes.insert(
            0,
            Node(
                package="idc_bridge",
                executable="viz",
                name="viz",
                namespace=arg["namespace"],
                parameters=[
                    str(resolve_config("viz.yaml")),
                    {"foxglove.enabled": arg["foxglove"].lower() in ("true", "1", "yes")},
                    *extra,
                ],
                output="screen",
            ),
        )
    bridge = nodes.pop()  # the bridge is last in the layout
    return [*actions, *nodes, TimerAction(period=float(arg["bridge_delay_s"]), actions=[bridge])]


def generate_launch_description():
    return LaunchDescription(
        [
            *(DeclareLaunchArgument(n, default_value=d, description=doc) for n, d, doc in ARGUMENTS),
            OpaqueFunction(function=_actions),
        ]
    )
