"""A recording turned into the signals the residual model works on, and the samples it may use.

* Electrical angle unwrapped with the encoder speed resolving the 2*pi ambiguity; the electrical
  speed at each sample is the central difference of that angle (exact for the simulator's logs).
  The lab drive logs its *extrapolated* angle (last encoder capture + held speed x time), corrected by
  up to ~2 rad when a capture arrives: detected (the increments equal the held speed x Ts) and
  replaced by the shape-preserving interpolation through the samples right after each correction.
  A noisy angle (robust spread of its second difference > 0.02 rad; the lab's is 0.05-0.15 rad) gets
  its speed from a +-2 sample difference, and the torque balance averages the window-edge speeds over
  5 samples (errors in a regressor bias the fitted inertia towards zero).
* Rotor-frame (encoder-frame) current and voltage. The logged voltage is turned forward by
  we * TD0: the simulator computes a PWM period's command at the period's first angle and holds it
  while the rotor turns, so the voltage acting on the rotor frame leads the logged one by half a PWM
  period on average (TD0 = current_pi.ts_s / 2). With it the clean simulator satisfies the quasi-static
  voltage equation exactly in steady state.
* Masks: idle samples (no voltage, no current: nothing to explain) and drive events (angle frozen
  while the drive is active, e.g. an alignment after a trip; voltage and current collapsing to zero
  while the rotor turns, a trip) are excluded from fitting and from the gap; the report counts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bldc_core.params import SimParams
from bldc_core.units import RAD_S_PER_RPM

#: Half a PWM period: the mean lead of the applied over the logged rotor-frame voltage (see above).
TD0_S = float(SimParams().current_pi.ts_s) / 2.0
POLE_PAIRS = SimParams().motor.pole_pairs
JUMP_MIN_A = 0.1
ANGLE_NOISE_RAD = 0.02


@dataclass
class Signals:
    name: str
    ts: float
    t: np.ndarray
    theta: np.ndarray        # logged electrical angle (rad, wrapped)
    theta_u: np.ndarray      # unwrapped
    we: np.ndarray           # electrical speed at the samples (rad/s)
    w_enc: np.ndarray        # encoder speed as logged (rad/s mechanical)
    i_ab: np.ndarray         # complex alpha + j beta (A)
    v_ab: np.ndarray
    i: np.ndarray            # rotor (encoder) frame current
    v: np.ndarray            # rotor-frame voltage, turned forward by we * TD0
    valid: np.ndarray        # samples used for fitting
    settled: np.ndarray      # valid and not next to a current step: where the gap is measured
    jump: np.ndarray         # interval k -> k+1 holds a current step (len n-1)
    idle: np.ndarray
    event: np.ndarray        # drive events (alignment, trip)
    pole_pairs: int = POLE_PAIRS
    meta: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.t)

    @property
    def w(self):
        """Mechanical speed at the samples (rad/s)."""
        return self.we / self.pole_pairs


def _runs(mask):
    """(start, length) of each run of True."""
    m = np.r_[False, np.asarray(mask, bool), False]
    d = np.diff(m.astype(int))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return list(zip(starts, ends - starts))


def _dilate(mask, k):
    if k <= 0 or not mask.any():
        return mask
    out = mask.copy()
    for s in range(1, k + 1):
        out[s:] |= mask[:-s]
        out[:-s] |= mask[s:]
    return out


def _extrapolated(d, a0, a1):
    """Is the logged angle the drive's extrapolation (last encoder capture + held speed * time)? Then
    nearly every increment equals the held encoder speed times the sample time exactly."""
    # a rotor cannot change its angle increment by half a radian within 10 ms (that would take
    # ~50 krpm/s at 100 Hz); an extrapolating drive does it at every late capture
    big = np.minimum(np.abs(d - a0), np.abs(d - a1)) > 0.5
    return bool(big.sum() >= 10)


def _reconstruct_angle(t, th_u, d, a0, a1):
    """The lab drive logs its extrapolated angle, corrected by up to ~2 rad when a new encoder capture
    arrives (sparse at low speed). The samples right after a correction carry the fresh capture; the
    rotor angle is taken as the shape-preserving interpolation through them."""
    from scipy.interpolate import PchipInterpolator

    corr = np.minimum(np.abs(d - a0), np.abs(d - a1)) > np.maximum(0.02, 0.03 * np.abs(a0))
    knots = np.r_[0, np.flatnonzero(corr) + 1, len(t) - 1]
    knots = np.unique(knots)
    if len(knots) < 4:
        return th_u
    return PchipInterpolator(t[knots], th_u[knots])(t)


def _has(rec, key):
    try:
        return key in rec
    except TypeError:
        return False


def prepare(rec, pole_pairs: int = POLE_PAIRS, td0_s: float = TD0_S) -> Signals:
    t = np.asarray(rec["t"], float)
    ts = float(np.median(np.diff(t)))
    th = np.asarray(rec["theta_e"], float)
    w_enc = np.asarray(rec["omega"], float) * RAD_S_PER_RPM
    i_ab = np.asarray(rec["ia"], float) + 1j * np.asarray(rec["ib"], float)
    v_ab = np.asarray(rec["va"], float) + 1j * np.asarray(rec["vb"], float)
    n = len(t)
    # unwrap: the advance predicted by the encoder speed picks the 2*pi branch
    d = np.diff(th)
    pred = pole_pairs * 0.5 * (w_enc[1:] + w_enc[:-1]) * np.diff(t)
    d = pred + (d - pred + np.pi) % (2 * np.pi) - np.pi
    th_u = np.r_[th[0], th[0] + np.cumsum(d)]
    th_log = th_u
    adv = pole_pairs * w_enc * ts
    extrap = _extrapolated(d, adv[:-1], adv[1:])
    if extrap:
        th_u = _reconstruct_angle(t, th_u, d, adv[:-1], adv[1:])
        th = th_u
    # angle noise: robust spread of the second difference (the simulator's: < 0.01 rad; the lab's
    # encoder angle: 0.05-0.15 rad). A noisy angle gets a wider difference for the speed
    d2 = np.diff(th_u, 2) if n > 3 else np.zeros(1)
    angle_noise = 1.4826 * float(np.median(np.abs(d2 - np.median(d2))))
    span = 2 if angle_noise > ANGLE_NOISE_RAD else 1
    if n > 2 * span + 1:
        we = np.empty(n)
        we[span:-span] = (th_u[2 * span:] - th_u[:-2 * span]) / (t[2 * span:] - t[:-2 * span])
        we[:span] = (th_u[span] - th_u[0]) / (t[span] - t[0])
        we[-span:] = (th_u[-1] - th_u[-1 - span]) / (t[-1] - t[-1 - span])
    else:
        we = np.gradient(th_u, t) if n > 2 else np.zeros(n)
    rot = np.exp(-1j * th)
    i = i_ab * rot
    v = v_ab * rot * np.exp(1j * we * td0_s)
    # masks
    idle = (np.abs(v_ab) < 0.05) & (np.abs(i_ab) < 0.03)
    frozen = np.r_[False, np.abs(np.diff(th)) < 1e-9]
    frozen = frozen | np.r_[frozen[1:], False]
    event = np.zeros(n, bool)
    for s, ln in _runs(frozen & ~idle):
        if ln >= 3:
            event[s:s + ln] = True
    for s, ln in _runs(idle):  # a collapse to zero in the middle of a run, while the rotor turns
        if s > 0 and s + ln < n and np.abs(we[max(0, s - 2):s + ln + 2]).max() > 5.0:
            event[s:s + ln] = True
    event = _dilate(event, 2)
    valid = ~idle & ~event
    # current steps: the reference changed inside the interval, so the two snapshots belong to
    # different states and no quasi-static 100 Hz model explains the samples at either end
    di = np.abs(np.diff(i))
    dv = di[valid[1:] & valid[:-1]] if n > 1 else di
    med = float(np.median(dv)) if dv.size else 0.0
    thr = max(JUMP_MIN_A, med + 6 * 1.4826 * float(np.median(np.abs(dv - med))) if dv.size else JUMP_MIN_A)
    jump = di > thr
    settled = valid & ~np.r_[False, jump] & ~np.r_[jump, False]
    return Signals(getattr(rec, "name", "recording"), ts, t, th, th_u, we, w_enc, i_ab, v_ab, i, v, valid,
                   settled, jump, idle, event, pole_pairs,
                   meta={"jump_threshold_a": thr, "angle_extrapolated": bool(extrap), "angle_noise_rad": angle_noise,
                         "speed_ramp_samples": 5 if angle_noise > ANGLE_NOISE_RAD else 1,
                         "angle_correction_rms_rad": float(np.sqrt(np.mean((th_log - th_u) ** 2))),
                         # the logged speed reference (for the closed-loop replay), None if not logged
                         "r_rpm": np.asarray(rec["r"], float).copy() if _has(rec, "r") else None})
