<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dynoslam_tools</name>
  <version>0.1.0</version>
  <description>DynoSLAM command line: the dynoslam command, launcher, MCAP recorder and replayer.</description>
  <maintainer email="maintainers@dynoslam.org">DynoSLAM maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>dynoslam_backend</exec_depend>
  <exec_depend>dynoslam_common</exec_depend>
  <exec_depend>dynoslam_experiments</exec_depend>
  <exec_depend>dynoslam_msgs</exec_depend>
  <exec_depend>dynoslam_planner</exec_depend>
  <exec_depend>dynoslam_predictor</exec_depend>
  <exec_depend>dynoslam_sim</exec_depend>
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
