"""ROS 2 adapter of uart_link (the node only)."""
