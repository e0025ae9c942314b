<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>idc_bridge</name>
  <version>0.1.0</version>
  <description>Vehicle and simulation bridge for Integrated Decision and Control: CAN interface with DBC, RTK to map frame, ego-state fusion, SUMO co-simulation, command gate and a simulated vehicle.</description>
  <maintainer email="idc@example.com">IDC maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- run dependencies, by rosdep key: `rosdep install` installs them (docs/PACKAGING.md) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>idc_planning</exec_depend>
  <exec_depend>idc_control</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <!-- pip-installed rosdep keys (rosdep runs pip for them) -->
  <exec_depend>python3-cantools-pip</exec_depend>
  <exec_depend>pymap3d-pip</exec_depend>
  <!-- Python dependencies without a rosdep key (checked against ros/rosdistro rosdep/python.yaml): install them
       with `python3 -m pip install -r requirements/car.txt` (pinned; see docs/PACKAGING.md): crccheck (E2E
       checksums), eclipse-sumo, libsumo, sumolib and traci (SUMO around the car: Ubuntu's sumo package has no
       libsumo for Python), mcap and mcap-ros2-support (recording); foxglove-sdk only for the desk's live view
       (requirements/dev.txt) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
