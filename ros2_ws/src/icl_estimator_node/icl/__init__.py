"""In-context-learning transformer speed estimator (Colombo et al. 2025), pure torch/numpy, no rclpy."""
