"""The one place for reference-frame transforms (amplitude-invariant Clarke, as in ST MCSDK).

Complex convention: x_ab = x_alpha + j x_beta, x_dq = x_d + j x_q, x_ab = x_dq * exp(j theta_e),
with the d axis on the rotor magnet flux. Works on scalars and numpy arrays alike.
"""

import numpy as np

SQRT3 = np.sqrt(3.0)


def clarke(a, b, c):
    """Phase quantities -> (alpha, beta), amplitude invariant."""
    alpha = (2.0 * a - b - c) / 3.0
    beta = (b - c) / SQRT3
    return alpha, beta


def inv_clarke(alpha, beta):
    """(alpha, beta) -> phase quantities (a, b, c), zero-sequence free."""
    a = alpha
    b = -0.5 * alpha + 0.5 * SQRT3 * beta
    c = -0.5 * alpha - 0.5 * SQRT3 * beta
    return a, b, c


def park(alpha, beta, theta_e):
    """(alpha, beta) -> (d, q) in the frame at electrical angle theta_e."""
    c, s = np.cos(theta_e), np.sin(theta_e)
    return c * alpha + s * beta, -s * alpha + c * beta


def inv_park(d, q, theta_e):
    """(d, q) -> (alpha, beta)."""
    c, s = np.cos(theta_e), np.sin(theta_e)
    return c * d - s * q, s * d + c * q


def wrap_angle(theta):
    """Wrap to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi
