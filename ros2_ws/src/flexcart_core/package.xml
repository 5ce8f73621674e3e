<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexcart_core</name>
  <version>0.1.0</version>
  <description>The pure core of flexcart (no ROS): rig parameters, model, quantizers, rig, PD law, spec, stepinfo, closed loop, scans, robust design, chains, simulation.</description>
  <maintainer email="flexcart@example.org">flexcart developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-sympy</exec_depend>
  <exec_depend>python3-dask-distributed</exec_depend>
  <exec_depend>python3-control</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
