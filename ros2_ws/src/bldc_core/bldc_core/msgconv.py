"""Conversions between the pure types (estimator.Sample / Estimate) and the ROS messages of topics.py.

Message classes are imported inside the functions, so importing this module needs no ROS; only
calling a converter does (sensor_msgs, geometry_msgs, std_msgs, builtin_interfaces).

Samples (`/bldc/samples`, sensor_msgs/JointState): name = SAMPLE_FIELDS, SI values in `position`.
`velocity` and `effort` are filled with NaN ("not measured"), one per name: rclpy serialises a
JointState with *empty* float64 sequences with 8 stray bytes that rosbags rejects, and JointState
readers expect each non-empty sequence to match `name`.
"""

from __future__ import annotations

import math
from array import array
from typing import NamedTuple

from .estimator import Estimate, Sample
from .topics import SAMPLE_FIELDS

_NAN6 = array("d", [math.nan] * len(SAMPLE_FIELDS))
_NS = 1_000_000_000


class DriveSample(NamedTuple):
    """A sample as the estimators see it, plus the drive's encoder angle (electrical rad) and speed
    (mechanical rad/s) -- the ground truth for scoring, never an estimator input."""

    sample: Sample
    theta_e_rad: float
    omega_rad_s: float


# --- time stamps ---------------------------------------------------------------------------------

def stamp_from_ns(ns: int):
    from builtin_interfaces.msg import Time

    ns = int(ns)
    return Time(sec=ns // _NS, nanosec=ns % _NS)


def stamp_from_seconds(t_s: float):
    return stamp_from_ns(round(t_s * _NS))


def stamp_to_ns(stamp) -> int:
    return stamp.sec * _NS + stamp.nanosec


def stamp_to_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


# --- samples -------------------------------------------------------------------------------------

def sample_to_msg(sample: Sample, theta_e_rad: float = math.nan, omega_rad_s: float = math.nan,
                  frame_id: str = "", stamp=None, msg=None):
    """Sample (+ encoder angle/speed, NaN when unknown) -> JointState. `stamp` defaults to sample.t_s;
    pass `msg` to refill a message in place (the 1 kHz publisher reuses one)."""
    from sensor_msgs.msg import JointState

    if msg is None:
        msg = JointState()
        msg.name = list(SAMPLE_FIELDS)
        msg.velocity = _NAN6
        msg.effort = _NAN6
    msg.header.stamp = stamp if stamp is not None else stamp_from_seconds(sample.t_s)
    msg.header.frame_id = frame_id
    msg.position = array("d", (sample.va, sample.vb, sample.ia, sample.ib, theta_e_rad, omega_rad_s))
    return msg


def values_to_msg(t_ns: int, values, frame_id: str = "", msg=None):
    """Fast path for publishers: six floats in SAMPLE_FIELDS order, stamp in integer nanoseconds."""
    from sensor_msgs.msg import JointState

    if msg is None:
        msg = JointState()
        msg.name = list(SAMPLE_FIELDS)
        msg.velocity = _NAN6
        msg.effort = _NAN6
        msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(t_ns), _NS)
    msg.position = array("d", values)
    return msg


def msg_to_sample(msg) -> DriveSample:
    """JointState -> DriveSample. Names may come in any order; a missing current or voltage is an error
    naming the field, a missing theta_e/omega becomes NaN."""
    names = tuple(msg.name)
    pos = msg.position
    if len(pos) != len(names):
        raise ValueError(f"JointState has {len(names)} names but {len(pos)} positions")
    if names == SAMPLE_FIELDS:
        va, vb, ia, ib, th, w = pos
    else:
        idx = {n: i for i, n in enumerate(names)}
        missing = [f for f in SAMPLE_FIELDS[:4] if f not in idx]
        if missing:
            raise ValueError(f"JointState lacks sample field(s) {missing}; expected names {list(SAMPLE_FIELDS)}")
        va, vb, ia, ib, th, w = (pos[idx[f]] if f in idx else math.nan for f in SAMPLE_FIELDS)
    return DriveSample(Sample(stamp_to_seconds(msg.header.stamp), va, vb, ia, ib), th, w)


# --- estimates -----------------------------------------------------------------------------------

def estimate_to_msg(est: Estimate, name: str | None = None, stamp=None):
    """Estimate -> TwistWithCovarianceStamped: angular.z = omega (mechanical rad/s), covariance[35] =
    variance ((rad/s)^2, -1 when unknown), frame_id = estimator name. An invalid estimate (warming up,
    rejected input) is sent with covariance[35] = -1 and NaN speed, so it can never be scored as real."""
    from geometry_msgs.msg import TwistWithCovarianceStamped

    msg = TwistWithCovarianceStamped()
    msg.header.stamp = stamp if stamp is not None else stamp_from_seconds(est.t_s)
    msg.header.frame_id = name if name is not None else est.name
    var = est.variance if (est.valid and math.isfinite(est.variance) and est.variance >= 0) else -1.0
    msg.twist.twist.angular.z = float(est.omega_rad_s) if est.valid else math.nan
    msg.twist.covariance[35] = var
    return msg


def msg_to_estimate(msg) -> Estimate:
    w = msg.twist.twist.angular.z
    var = float(msg.twist.covariance[35])
    return Estimate(t_s=stamp_to_seconds(msg.header.stamp), omega_rad_s=w,
                    variance=var if var >= 0 else math.nan, name=msg.header.frame_id, valid=math.isfinite(w))


# --- speed reference -----------------------------------------------------------------------------

def speed_ref_to_msg(omega_rad_s: float):
    from std_msgs.msg import Float64

    return Float64(data=float(omega_rad_s))


def msg_to_speed_ref(msg) -> float:
    """Float64 (mechanical rad/s) -> float; a non-finite reference is an error."""
    v = float(msg.data)
    if not math.isfinite(v):
        raise ValueError(f"speed reference must be finite rad/s, got {v}")
    return v
