<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>idc_planning</name>
  <version>0.1.0</version>
  <description>Static path planning for Integrated Decision and Control: scenario model, cubic Bezier candidate paths, path queries and the planner node.</description>
  <maintainer email="idc@example.com">IDC maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- run dependencies, by rosdep key: `rosdep install` installs them (docs/PACKAGING.md) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Python dependencies without a rosdep key (checked against ros/rosdistro rosdep/python.yaml): install them
       with `python3 -m pip install -r requirements/car.txt` (pinned; see docs/PACKAGING.md): torch (only the
       batched path queries of training import it) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
