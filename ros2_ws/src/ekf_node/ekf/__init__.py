"""EKF speed estimator on the PMSM model (pure numpy, no rclpy): filter, calibration, tuning."""
