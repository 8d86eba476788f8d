"""bldc-icl core: the facts every node and tool shares, with no rclpy import."""

__version__ = "0.1.0"
