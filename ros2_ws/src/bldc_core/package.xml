<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>bldc_core</name>
  <version>0.1.0</version>
  <description>Pure-Python core of bldc-icl: motor parameters, frames, units, recordings, scoring, topic contract and the bldc CLI. Imports no rclpy.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>python3-numpy</exec_depend>
  <!-- only the ROS adapters (msgconv, rosqos, rosparams, estimator_node) need these -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
