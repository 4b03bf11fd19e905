<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- Built by SCAFusion's Makefile into .venv only (interfaces/COLCON_IGNORE keeps colcon
       away): a ROS 2 install uses the system vision_msgs package. -->
  <name>vision_msgs</name>
  <version>4.1.1</version>
  <description>vision_msgs 3D detection messages: the subset SCAFusion builds from wheels.</description>
  <maintainer email="perception@lunar-rover.example">Lunar rover perception team</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
