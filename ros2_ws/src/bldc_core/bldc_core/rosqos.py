"""rclpy QoS profiles built from the plain-data table `topics.QOS` (rclpy is imported on first call)."""

from __future__ import annotations

from .topics import QOS


def qos(kind: str, depth: int | None = None):
    """QoSProfile for a kind of topic in topics.QOS ('samples', 'estimate', 'speed_ref', 'clock',
    'sensor_data'), optionally with another history depth."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind not in QOS:
        raise ValueError(f"unknown QoS kind {kind!r}; choose from {', '.join(QOS)}")
    d = QOS[kind]
    return QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE if d["reliability"] == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        history=HistoryPolicy.KEEP_LAST if d["history"] == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=int(depth if depth is not None else d["depth"]),
        durability=DurabilityPolicy.VOLATILE if d["durability"] == "volatile" else DurabilityPolicy.TRANSIENT_LOCAL)


#: Choices for the sample stream's QoS (sim node parameter `qos`, `bldc bench sim-node --qos`).
SAMPLE_QOS_CHOICES = ("reliable", "sensor_data", "best_effort_deep")


def samples_qos(choice: str = "reliable"):
    """'reliable' (the contract), 'sensor_data' (best effort, depth 5) or 'best_effort_deep' (depth 1000)."""
    if choice == "reliable":
        return qos("samples")
    if choice == "sensor_data":
        return qos("sensor_data")
    if choice == "best_effort_deep":
        return qos("sensor_data", depth=QOS["samples"]["depth"])
    raise ValueError(f"unknown sample QoS {choice!r}; choose from {', '.join(SAMPLE_QOS_CHOICES)}")
