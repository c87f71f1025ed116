<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>acpo_learner</name>
  <version>0.1.0</version>
  <description>ACPO and constrained policy-optimisation baselines: learner core, offline runner, learner and executor nodes.</description>
  <maintainer email="maintainers@acpo-stack.org">ACPO stack maintainers</maintainer>
  <license>Apache-2.0</license>
  <depend>acpo_msgs_py</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <depend>safe_sim_bridge</depend>
  <!-- torch, mujoco, gymnasium, safetensors and rosbags (acpo-record) come from
       requirements.txt (pip), as the Jazzy guide on Python packages recommends; rosdep has
       no pinned keys for them. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
