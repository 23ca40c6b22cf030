<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gsdrive_sim</name>
  <version>0.1.0</version>
  <description>GSDrive simulator: 3D Gaussian Splatting street scenes rendered to six cameras, driving dynamics, rewards, probing, and the sim node.</description>
  <maintainer email="gsdrive@example.com">GSDrive-ROS developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>gsdrive_msgs_py</exec_depend>
  <exec_depend>gsdrive_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <!-- /tf and /tf_static: the installed tf2_msgs, or ros_ws/src/tf2_msgs_fallback -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
