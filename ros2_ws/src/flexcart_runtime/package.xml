<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexcart_runtime</name>
  <version>0.1.0</version>
  <description>Node runtime shared by the flexcart nodes: signal-safe entry, executor set-up and shutdown, checked parameters, rate-limited logs, the lockstep direct wait.</description>
  <maintainer email="flexcart@example.org">flexcart developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
