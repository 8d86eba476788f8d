"""ROS 2 adapter for the transformer estimator."""
