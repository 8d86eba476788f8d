"""Unit conversions. SI inside, rpm only at the user edge (the lab's data is in rpm)."""

import math

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
RAD_S_PER_RPM = 1.0 / RPM_PER_RAD_S

#: Estimator sample time of the paper (100 Hz) and the drive's sample stream (1 kHz).
TS_ESTIMATOR_S = 0.01
TS_SAMPLE_S = 0.001


def rpm_to_rad_s(omega_rpm):
    return omega_rpm * RAD_S_PER_RPM


def rad_s_to_rpm(omega_rad_s):
    return omega_rad_s * RPM_PER_RAD_S


def mech_to_elec(omega_m, pole_pairs):
    return omega_m * pole_pairs


def alias_limit_rpm(pole_pairs, ts_s=TS_ESTIMATOR_S):
    """Mechanical speed whose electrical angle advances by pi per sample: above it, samples alias."""
    return math.pi / (pole_pairs * ts_s) * RPM_PER_RAD_S
