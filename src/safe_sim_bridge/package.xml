<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>safe_sim_bridge</name>
  <version>0.1.0</version>
  <description>MuJoCo safety tasks compatible with Safety-Gymnasium, and the ROS 2 simulation node.</description>
  <maintainer email="maintainers@acpo-stack.org">ACPO stack maintainers</maintainer>
  <license>Apache-2.0</license>
  <depend>acpo_msgs_py</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- torch, mujoco, gymnasium and safetensors come from requirements.txt (pip), as the
       Jazzy guide on Python packages recommends; rosdep has no pinned keys for them. -->
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
