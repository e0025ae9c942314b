<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>idc_control</name>
  <version>0.1.0</version>
  <description>Dynamic optimal tracking for Integrated Decision and Control: vehicle and prediction models, observation encoder, constraints, actor/critic runtime, QP shield and the 10 Hz tracker node.</description>
  <maintainer email="idc@example.com">IDC maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- run dependencies, by rosdep key: `rosdep install` installs them (docs/PACKAGING.md) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>idc_planning</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- rosdep defines python3-numba for Debian and Ubuntu up to focal only; on noble pip installs it from
       requirements/car.txt (rosdep install -r goes on past it) -->
  <exec_depend>python3-numba</exec_depend>
  <!-- Python dependencies without a rosdep key (checked against ros/rosdistro rosdep/python.yaml): install them
       with `python3 -m pip install -r requirements/car.txt` (pinned; see docs/PACKAGING.md): torch (actor and
       critic), daqp and osqp (the shield's QP); casadi only for the MPC baseline (requirements/training.txt),
       tqdm only for the benchmarks (requirements/training.txt) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
