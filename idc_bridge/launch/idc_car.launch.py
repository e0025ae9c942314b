"""Launch the IDC stack on the car (ROS 2 Jazzy install with `launch_ros`).

    ros2 launch idc_bridge idc_car.launch.py task:=left

Starts planner, tracker and bridge, each with the parameter file its package installs under
share/<package>/config.
The bridge talks to the car over SocketCAN (``can0`` by default, see config/bridge.yaml, ``mode: car``); the
command gate starts disengaged. Request engagement with
``ros2 topic pub --once /idc/engage std_msgs/msg/Bool "{data: true}"``, then switch the car's engage switch on
(VEHICLE_STATUS.DriverEngage in config/vehicle.dbc): only that engages; watch ``/idc/engage_state``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    def config(package: str, name: str) -> str:
        return os.path.join(get_package_share_directory(package), "config", name)

    task = LaunchConfiguration("task")
    common = {"task": task}
    return LaunchDescription([
        DeclareLaunchArgument("task", default_value="left", description="left, straight or right"),
        Node(package="idc_planning", executable="planner", name="planner",
             parameters=[config("idc_planning", "planner.yaml"), common]),
        Node(package="idc_control", executable="tracker", name="tracker",
             parameters=[config("idc_control", "tracker.yaml"), common]),
        Node(package="idc_bridge", executable="bridge", name="bridge",
             parameters=[config("idc_bridge", "bridge.yaml"), common]),
    ])
