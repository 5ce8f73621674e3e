<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexcart_plant</name>
  <version>0.1.0</version>
  <description>The simulated Quanser IP02 + Linear Flexible Joint rig: the plant node (a thin ROS shell around flexcart_core.rig).</description>
  <maintainer email="flexcart@example.org">flexcart developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>flexcart_msgs</exec_depend>
  <exec_depend>flexcart_core</exec_depend>
  <exec_depend>flexcart_runtime</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
