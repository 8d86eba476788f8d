<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>uart_bridge_node</name>
  <version>0.1.0</version>
  <description>UART bridge to the EVSPIN32G4 drive (ST Motor Control Protocol over ASPEP, pure-Python uart_link), its ROS 2 node and a pseudo-terminal board emulator driven by the simulator.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>bldc_core</exec_depend>
  <exec_depend>bldc_sim_node</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
