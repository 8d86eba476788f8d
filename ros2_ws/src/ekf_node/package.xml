<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ekf_node</name>
  <version>0.1.0</version>
  <description>EKF speed estimator baseline on the PMSM model (ekf, pure numpy: filter, calibration, tuning) and the ROS 2 node publishing its 100 Hz estimate.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>bldc_core</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>bldc_sim_node</exec_depend>  <!-- bldc ekf tune: simulated tuning runs -->
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
