<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>bldc_bringup</name>
  <version>0.1.0</version>
  <description>Launch files and parameter YAML for the lab PC: simulated or real drive, transformer and EKF estimators, MCAP recorder.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>bldc_sim_node</exec_depend>
  <exec_depend>icl_estimator_node</exec_depend>
  <exec_depend>ekf_node</exec_depend>
  <exec_depend>bldc_tools</exec_depend>
  <exec_depend>uart_bridge_node</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
