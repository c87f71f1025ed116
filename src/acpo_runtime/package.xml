<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>acpo_runtime</name>
  <version>0.1.0</version>
  <description>Light policy runtime for robots: a trained ACPO policy file acted on with numpy (no torch, no MuJoCo), and a deployment node on plain observation and action topics.</description>
  <maintainer email="maintainers@acpo-stack.org">ACPO stack maintainers</maintainer>
  <license>Apache-2.0</license>
  <!-- acpo_msgs_py for the parameter and node-running helpers only (it imports neither torch
       nor MuJoCo); safetensors comes from pip, as for acpo_learner (no pinned rosdep key). -->
  <depend>acpo_msgs_py</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
