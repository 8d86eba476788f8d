"""ROS 2 adapter for the simulator."""
