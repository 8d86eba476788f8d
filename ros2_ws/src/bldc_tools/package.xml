<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>bldc_tools</name>
  <version>0.1.0</version>
  <description>The lab workflow around the bldc-icl nodes: MCAP recorder and replay nodes, bag read/recover/import, offline score report, the `bldc up` launcher, `bldc demo` and `bldc bench pipeline`.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>bldc_core</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
