<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.99</version>
  <description>Fallback for ROS 2 Jazzy's tf2_msgs where no tf2 is installed (PyPI has no
    tf2_msgs wheel): TFMessage only, the type of /tf and /tf_static, with the same
    definition and type hash, so the sim node can publish TF live. Where an installed
    tf2_msgs is found (a real ROS 2 install), this package builds nothing and the installed
    one is used.</description>
  <maintainer email="gsdrive@example.com">GSDrive-ROS developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
