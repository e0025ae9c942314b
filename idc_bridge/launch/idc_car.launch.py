"""Launch the IDC stack on the car (ROS 2 Jazzy install with `launch_ros`).

    ros2 launch idc_bridge idc_car.launch.py task:=left
    ros2 launch idc_bridge idc_car.launch.py namespace:=car1 can_channel:=can1 params_file:=/etc/idc/car1.yaml

Starts planner, tracker and bridge, each with the parameter file its package installs under
share/<package>/config, then ``params_file`` if given (sections per node: ``tracker:`` or ``/**/tracker:``; a
key a node does not declare makes it refuse to start), and the recorder (``record:=true``, the default: the
``idc/*`` topics to MCAP and the CAN bus to a BLF log under ``record_dir``, see docs/RECORD_REPLAY.md);
``viz:=true`` adds the viz node for RViz and Foxglove (``foxglove:=true``: its server on 127.0.0.1).
The bridge talks to the car over SocketCAN (``can_interface``/``can_channel``, ``socketcan``/``can0`` by
default, ``mode: car``); the command gate starts disengaged. Request engagement with
``ros2 topic pub --once /idc/engage std_msgs/msg/Bool "{data: true}"``, then switch the car's engage switch on
(VEHICLE_STATUS.DriverEngage in config/vehicle.dbc): only that engages; watch ``/idc/engage_state``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = (
    ("namespace", "", "namespace of every node (topics under /<namespace>/idc/...)"),
    ("params_file", "", "extra ROS parameter file for every node, after its shipped one ('' = none)"),
    ("task", "left", "left, straight or right"),
    ("can_interface", "socketcan", "python-can interface of the car's CAN bus"),
    ("can_channel", "can0", "its channel (SocketCAN device)"),
    ("record", "true", "record the drive (MCAP + CAN log) with the recorder node"),
    ("record_dir", "recordings", "folder the recordings go into"),
    ("viz", "false", "start the viz node: markers for RViz and Foxglove (docs/VISUALIZATION.md)"),
    ("foxglove", "false", "with viz: its Foxglove WebSocket server on 127.0.0.1:8765"),
)
#: (package, executable, shipped parameter file) of the car's nodes
NODES = (
    ("idc_planning", "planner", "planner.yaml"),
    ("idc_control", "tracker", "tracker.yaml"),
    ("idc_bridge", "bridge", "bridge.yaml"),
)


def _config(package: str, name: str) -> str:
    return os.path.join(get_package_share_directory(package), "config", name)


def _actions(context):
    from idc_bridge.closed_loop import SINGLE_THREADED_MATH  # one thread per node's numerics, as benchmarked

    arg = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
    extra = [arg["params_file"]] if arg["params_file"] else []
    can = {"can.interface": arg["can_interface"], "can.channel": arg["can_channel"]}
    overrides = {
        "planner": {"task": arg["task"]},
        "tracker": {"task": arg["task"]},
        "bridge": {"task": arg["task"], **can},
    }
    nodes = [
        Node(
            package=pkg,
            executable=exe,
            name=exe,
            namespace=arg["namespace"],
            parameters=[_config(pkg, file), overrides[exe], *extra],
            additional_env=SINGLE_THREADED_MATH,
            output="screen",
        )
        for pkg, exe, file in NODES
    ]
    if arg["record"].lower() in ("true", "1", "yes"):
        nodes.append(
            Node(
                package="idc_bridge",
                executable="recorder",
                name="recorder",
                namespace=arg["namespace"],
                parameters=[{"output_dir": arg["record_dir"], **can}],
                output="screen",
            )
        )
    if arg["viz"].lower() in ("true", "1", "yes"):
        nodes.append(
            Node(
                package="idc_bridge",
                executable="viz",
                name="viz",
                namespace=arg["namespace"],
                parameters=[
                    _config("idc_bridge", "viz.yaml"),
                    {"foxglove.enabled": arg["foxglove"].lower() in ("true", "1", "yes")},
                    *extra,
                ],
                output="screen",
            )
        )
    return nodes


def generate_launch_description():
    return LaunchDescription(
        [
            *(DeclareLaunchArgument(n, default_value=d, description=doc) for n, d, doc in ARGUMENTS),
            OpaqueFunction(function=_actions),
        ]
    )
