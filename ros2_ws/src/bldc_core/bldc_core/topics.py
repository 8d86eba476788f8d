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
