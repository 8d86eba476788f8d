"""The ROS 2 interface contract: topic names, types, rates (docs/interfaces.md explains each).

Topics carry SI units (REP-103): rad/s, rad, V, A, s.
"""

NAMESPACE = "/bldc"

#: 1 kHz drive/simulator samples: sensor_msgs/JointState, names = SAMPLE_FIELDS, values in `position`.
SAMPLES = NAMESPACE + "/samples"
SAMPLE_FIELDS = ("v_alpha", "v_beta", "i_alpha", "i_beta", "theta_e", "omega")
SAMPLE_RATE_HZ = 1000.0

#: 100 Hz speed estimates, one topic per estimator: geometry_msgs/TwistWithCovarianceStamped,
#: twist.angular.z = omega (rad/s, mechanical), covariance[35] = its variance (-1 when unknown),
#: header.frame_id = the estimator's name.
ESTIMATE_PREFIX = NAMESPACE + "/estimate/"
ESTIMATE_RATE_HZ = 100.0

#: Speed reference to the drive (mechanical rad/s): std_msgs/Float64.
SPEED_REF = NAMESPACE + "/speed_ref"

#: Link and node health: diagnostic_msgs/DiagnosticArray.
DIAGNOSTICS = "/diagnostics"

CLOCK = "/clock"


def estimate_topic(name: str) -> str:
    return ESTIMATE_PREFIX + name


#: QoS of each topic as plain data (bldc_core.rosqos builds the rclpy profiles; docs/interfaces.md
#: has the measurement behind them). The 1 kHz stream is published in catch-up bursts after a machine
#: stall, so it is reliable with a 1 s deep history: best-effort SensorData lost samples in the bursts.
#: A reliable publisher still serves best-effort (SensorData) subscribers, losslessly only when reliable.
QOS = {
    "samples": {"reliability": "reliable", "history": "keep_last", "depth": 1000, "durability": "volatile"},
    "estimate": {"reliability": "reliable", "history": "keep_last", "depth": 100, "durability": "volatile"},
    "speed_ref": {"reliability": "reliable", "history": "keep_last", "depth": 10, "durability": "volatile"},
    "clock": {"reliability": "reliable", "history": "keep_last", "depth": 1, "durability": "volatile"},
    # best-effort, shallow: for tools that only want a live view and must never slow the stream down
    "sensor_data": {"reliability": "best_effort", "history": "keep_last", "depth": 5, "durability": "volatile"},
}
