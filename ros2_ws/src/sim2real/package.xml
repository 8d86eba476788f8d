<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sim2real</name>
  <version>0.1.0</version>
  <description>Sim-to-real gap diagnosis (pure Python, no rclpy): calibrate the motor on real recordings, localise the residual in time, operating region and frequency, fit each unmodelled effect of the simulator's library, rank them on holdout recordings (the `bldc diagnose` command), the withheld-effect benchmark and the estimator fine-tune on the diagnosed effect.</description>
  <maintainer email="dev@bldc-icl.example.com">bldc-icl developers</maintainer>
  <license>MIT</license>
  <exec_depend>bldc_core</exec_depend>
  <exec_depend>bldc_sim_node</exec_depend>
  <exec_depend>icl_estimator_node</exec_depend>  <!-- bldc diagnose-finetune -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
