"""ROS 2 adapter of the EKF estimator."""
