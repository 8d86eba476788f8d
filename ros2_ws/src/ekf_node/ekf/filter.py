"""Extended Kalman filter for sensorless speed estimation on the PMSM model (the paper's formulation).

State x = [id, iq, omega, theta_e]: rotor-frame currents (A), mechanical speed (rad/s), electrical
angle (rad, wrapped to [-pi, pi)). Inputs: stationary-frame voltages v_alpha, v_beta (V). Measurement:
stationary-frame currents i_alpha, i_beta (A). One step per 100 Hz sample (Ts = 10 ms).

Discretisation (docs/ekf.md derives it). At 10 ms the sample time is 2.5x the electrical time constant
Ls/Rs and the rotor turns up to 3 rad (electrical) per step, so forward Euler is useless. Instead the
electrical part is integrated *exactly* over the step for a frozen speed, in the complex rotor frame

    di/dt = a i + u(t),   a = -Rs/Ls - j w_e,   u(t) = (v_dq(t) - j w_e psi) / Ls,

with the voltage first-order held *in the rotor frame* between the two logged samples (the FOC keeps
v_dq nearly constant while v_alpha,beta rotate, so holding v_alpha,beta would be wrong by up to
3 rad):  i+ = E i + (G0 - G1) u0 + G1 u1,  E = e^{aT}, G0 = (E-1)/a, G1 = (E-1-aT)/(a^2 T).
Mechanics: omega+ = omega + T alpha, theta+ = theta + p T omega + p T^2 alpha / 2 with
alpha = (1.5 p psi iq - B omega - Tc tanh(omega/band))/J (J <= 0 gives a random-walk speed). The Jacobian is analytic.

Numerics: Joseph-form update, symmetrised covariance, angle wrapping, and a guard that resets the
filter when the state or covariance becomes non-finite / non-positive-definite, the speed leaves its
plausible range, or the averaged normalised innovation stays far above its expected value (divergence).
Non-finite inputs are rejected without touching the state.
"""

from __future__ import annotations

import cmath
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from bldc_core.estimator import Estimate, Sample

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default_config.json")
TWO_PI = 2.0 * math.pi


@dataclass
class EKFConfig:
    """EKF model, noise and robustness settings (SI units; the unit is in each name)."""

    # motor model used by the filter (calibrated values in default_config.json)
    rs_ohm: float = 0.355  # stator resistance
    ls_h: float = 1.4e-3  # stator inductance (Ld = Lq)
    psi_wb: float = 1.76e-2  # permanent-magnet flux linkage (lambda)
    j_kgm2: float = 0.0  # total inertia; <= 0 models the speed as a random walk
    b_nms: float = 0.0  # viscous friction
    coulomb_nm: float = 0.0  # Coulomb friction torque, smoothed as Tc tanh(omega / coulomb_band_rad_s)
    coulomb_band_rad_s: float = 1.0  # speed band of the smoothed Coulomb friction
    pole_pairs: int = 7  # pole pairs
    ts_s: float = 0.01  # filter step (the 100 Hz recordings)
    input_hold: str = "foh"  # voltage between samples, held in the rotor frame: foh (linear) or zoh (v(k-1))
    # process noise Q = diag(q_id, q_iq, q_omega, q_theta), per step
    q_id_a2: float = 1e-2  # d-current process noise variance per step
    q_iq_a2: float = 1e-2  # q-current process noise variance per step
    q_omega_rad2_s2: float = 1.0  # mechanical-speed process noise variance per step
    q_theta_rad2: float = 1e-3  # electrical-angle process noise variance per step
    # measurement noise R = r I
    r_a2: float = 1e-2  # current measurement noise variance (each of alpha, beta)
    # initial state and covariance P0 = diag(p0_...)
    omega0_rad_s: float = 0.0  # initial mechanical speed
    theta0_rad: float = 0.0  # initial electrical angle
    p0_i_a2: float = 1.0  # initial current variance (d and q)
    p0_omega_rad2_s2: float = 400.0  # initial speed variance
    p0_theta_rad2: float = 3.0  # initial angle variance
    # robustness
    omega_max_rad_s: float = 200.0  # |omega| above this is divergence (about 1900 rpm)
    nis_limit: float = 60.0  # averaged normalised innovation squared above this is divergence (2 when consistent)
    nis_window_steps: int = 100  # averaging window of the NIS test (1 s)
    max_gap_steps: int = 50  # a gap in the sample times longer than this many steps resets the filter
    acquire_emf_min_v: float = 0.3  # back-EMF below this at a reset means "at rest" (no angle information)
    # lock monitor: the estimate must agree with the measured back-EMF e = v - Rs i = j w_e psi e^{j theta}
    lock_emf_min_v: float = 0.6  # the monitor only looks at samples with |e| above this (EMF above the voltage jitter)
    lock_window_steps: int = 25  # averaging window of the monitor (0.25 s)
    lock_speed_tol_rel: float = 0.4  # lost lock when the averaged | |w_emf| - |w| | exceeds this fraction of |w_emf| ...
    lock_speed_tol_rad_s: float = 5.0  # ... plus this absolute margin
    lock_cos_min: float = 0.3  # lost lock when the averaged cos(EMF angle - estimated angle) falls below this
    name: str = "ekf"  # estimator name in Estimate.name / header.frame_id

    def validate(self) -> "EKFConfig":
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not math.isfinite(v):
                raise ValueError(f"EKF config {f.name} must be finite, got {v!r}")
        for n in ("rs_ohm", "ls_h", "psi_wb", "ts_s", "q_id_a2", "q_iq_a2", "r_a2", "p0_i_a2",
                  "p0_omega_rad2_s2", "p0_theta_rad2", "omega_max_rad_s", "nis_limit",
                  "coulomb_band_rad_s"):
            if getattr(self, n) <= 0:
                raise ValueError(f"EKF config {n} must be > 0, got {getattr(self, n)!r}")
        for n in ("q_omega_rad2_s2", "q_theta_rad2", "b_nms", "coulomb_nm"):
            if getattr(self, n) < 0:
                raise ValueError(f"EKF config {n} must be >= 0, got {getattr(self, n)!r}")
        if int(self.pole_pairs) != self.pole_pairs or self.pole_pairs < 1:
            raise ValueError(f"EKF config pole_pairs must be a whole number >= 1, got {self.pole_pairs!r}")
        if self.input_hold not in ("foh", "zoh"):
            raise ValueError(f"EKF config input_hold must be 'foh' or 'zoh', got {self.input_hold!r}")
        if self.nis_window_steps < 1 or self.lock_window_steps < 1 or self.max_gap_steps < 1:
            raise ValueError("EKF config nis_window_steps, lock_window_steps and max_gap_steps must be >= 1")
        return self

    def with_overrides(self, **options) -> "EKFConfig":
        known = {f.name for f in fields(self)}
        bad = [k for k in options if k not in known]
        if bad:
            raise ValueError(f"unknown EKF option(s) {bad}; known: {', '.join(sorted(known))}")
        return replace(self, **options).validate()


def load_config(path: str | Path | None = None) -> EKFConfig:
    """The shipped tuned configuration (or another JSON file with EKFConfig fields under "config")."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no EKF config file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc})") from None
    return EKFConfig().with_overrides(**data.get("config", data))


def save_config(cfg: EKFConfig, path: str | Path, meta: dict | None = None) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"config": asdict(cfg), "meta": meta or {}}
    tmp = p.with_name("." + p.name + ".part")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(p)
    return p


def _is_pd(P) -> bool:
    try:
        np.linalg.cholesky(P)
        return True
    except np.linalg.LinAlgError:
        return False


def _wrap(theta: float) -> float:
    return (theta + math.pi) % TWO_PI - math.pi


class EKF:
    """Streaming EKF: `reset()`, then `step(sample) -> Estimate` once per 100 Hz sample."""

    def __init__(self, config: EKFConfig | None = None):
        self.cfg = (config or EKFConfig()).validate()
        c = self.cfg
        self.name = c.name
        self._p = int(c.pole_pairs)
        self._kt = 1.5 * c.pole_pairs * c.psi_wb
        self._jinv = 1.0 / c.j_kgm2 if c.j_kgm2 > 0 else 0.0
        self._tcj = c.coulomb_nm * self._jinv
        self._Q = np.diag([c.q_id_a2, c.q_iq_a2, c.q_omega_rad2_s2, c.q_theta_rad2])
        self._P0 = np.diag([c.p0_i_a2, c.p0_i_a2, c.p0_omega_rad2_s2, c.p0_theta_rad2])
        self._nis_alpha = 1.0 / c.nis_window_steps
        self._eye = np.eye(4)
        self.resets = 0  # divergence resets since construction
        self.rejected = 0  # samples with NaN/inf rejected since construction
        self.reset()

    # --- interface ----------------------------------------------------------------------------------
    def reset(self, omega_rad_s: float | None = None, theta_rad: float | None = None) -> None:
        """Back to P0 and the given speed / angle; without them, to the configured initial state,
        re-acquired from the back-EMF of the first two samples (a rotor at rest keeps it)."""
        c = self.cfg
        self.x = np.array([0.0, 0.0, c.omega0_rad_s if omega_rad_s is None else float(omega_rad_s),
                           _wrap(c.theta0_rad if theta_rad is None else float(theta_rad))])
        self.P = self._P0.copy()
        self._acquire_pending = omega_rad_s is None and theta_rad is None
        self._v_prev = None  # previous voltage (complex alpha-beta), None before the first sample
        self._t_prev = None  # time of the previous accepted sample
        self._emf = self._emf_prev = 0j  # back-EMF seen in the last two samples (alpha-beta, V)
        self._nis = 2.0
        self._lock_dw = 0.0  # averaged |w_emf| - |w| (rad/s)
        self._lock_wm = 0.0  # averaged |w_emf| (rad/s)
        self._lock_cos = 1.0  # averaged cos of the angle error against the EMF
        self._lock_n = 0  # samples seen by the monitor since the last reset
        self._k = 0  # updates since the last reset
        self.last_reset_reason = ""

    def step(self, sample: Sample) -> Estimate:
        """One 100 Hz sample. A sample with NaN/inf, or not later than the previous one, is rejected
        (valid=False, state untouched); a gap of several periods is predicted through with the voltage
        held, a gap above max_gap_steps resets the filter."""
        c = self.cfg
        if not sample.is_finite():
            self.rejected += 1
            return self._estimate(sample.t_s, False)
        k = 1
        if self._t_prev is not None:
            k = int(round((sample.t_s - self._t_prev) / c.ts_s))
            if k < 1:
                self.rejected += 1
                return self._estimate(sample.t_s, False)
        v = complex(sample.va, sample.vb)
        e = v - c.rs_ohm * complex(sample.ia, sample.ib)
        if self._v_prev is not None and k > c.max_gap_steps:
            resets = self.resets + 1
            self.reset()
            self.resets, self.last_reset_reason = resets, f"gap of {k} steps in the samples"
        self._emf_prev, self._emf = (self._emf if k == 1 else 0j), e
        self._t_prev = sample.t_s
        if self._v_prev is not None:
            for _ in range(k - 1):
                self._predict(self._v_prev, self._v_prev)
            self._predict(self._v_prev, v)
            if self._acquire_pending and k == 1:
                self.x[2], self.x[3] = self.acquire(self._emf_prev, e)
                self._acquire_pending = False
        self._v_prev = v
        return self._estimate(sample.t_s, self._update(sample.ia, sample.ib))

    def _estimate(self, t_s: float, valid: bool) -> Estimate:
        return Estimate(t_s, float(self.x[2]), float(self.P[2, 2]), self.name, valid)

    # --- model -------------------------------------------------------------------------------------
    def predict_state(self, x, v0: complex, v1: complex):
        """f(x, u) and its Jacobian F (4x4) for one step from voltage v0 (start) to v1 (end)."""
        c = self.cfg
        T, p, L, psi = c.ts_s, self._p, c.ls_h, c.psi_wb
        i0 = complex(x[0], x[1])
        w, th = x[2], x[3]
        we = p * w
        a = complex(-c.rs_ohm / L, -we)
        E = cmath.exp(a * T)
        G0 = (E - 1.0) / a
        rot0 = cmath.exp(complex(0.0, -th))
        vd0 = v0 * rot0
        emf = complex(0.0, we * psi)
        u0 = (vd0 - emf) / L
        dG0 = (T * E - G0) / a  # dG0/da; da/dwe = -j
        if c.input_hold == "foh":
            G1 = (E - 1.0 - a * T) / (a * a * T)
            dG1 = (G0 - 2.0 * G1) / a
            vd1 = v1 * rot0 * cmath.exp(complex(0.0, -we * T))
            u1 = (vd1 - emf) / L
            i1 = E * i0 + (G0 - G1) * u0 + G1 * u1
            di_dth = ((G0 - G1) * vd0 + G1 * vd1) * (-1j / L)
            di_dwe = (-1j * T) * E * i0 - 1j * ((dG0 - dG1) * u0 + dG1 * u1) \
                + (G0 - G1) * (-1j * psi / L) + G1 * (-1j * (T * vd1 + psi) / L)
        else:
            i1 = E * i0 + G0 * u0
            di_dth = G0 * vd0 * (-1j / L)
            di_dwe = (-1j * T) * E * i0 - 1j * dG0 * u0 + G0 * (-1j * psi / L)
        di_dw = di_dwe * p
        kj = self._kt * self._jinv
        if self._tcj:
            th_c = math.tanh(w / c.coulomb_band_rad_s)
            alpha = kj * x[1] - c.b_nms * self._jinv * w - self._tcj * th_c
            bj = (c.b_nms + c.coulomb_nm * (1.0 - th_c * th_c) / c.coulomb_band_rad_s) * self._jinv  # -d alpha/d omega
        else:
            bj = c.b_nms * self._jinv
            alpha = kj * x[1] - bj * w
        w1 = w + T * alpha
        th1 = _wrap(th + p * T * w + 0.5 * p * T * T * alpha)
        xn = np.array([i1.real, i1.imag, w1, th1])
        F = np.array([[E.real, -E.imag, di_dw.real, di_dth.real],
                      [E.imag, E.real, di_dw.imag, di_dth.imag],
                      [0.0, T * kj, 1.0 - T * bj, 0.0],
                      [0.0, 0.5 * p * T * T * kj, p * T * (1.0 - 0.5 * T * bj), 1.0]])
        return xn, F

    @staticmethod
    def measure(x):
        """h(x) = i_alpha,beta and its Jacobian H (2x4)."""
        cs, sn = math.cos(x[3]), math.sin(x[3])
        idd, iq = x[0], x[1]
        ha, hb = cs * idd - sn * iq, sn * idd + cs * iq
        return (ha, hb), np.array([[cs, -sn, 0.0, -hb], [sn, cs, 0.0, ha]])

    # --- filter ------------------------------------------------------------------------------------
    def _predict(self, v0: complex, v1: complex) -> None:
        self.x, F = self.predict_state(self.x, v0, v1)
        self.P = F @ self.P @ F.T + self._Q

    def _update(self, ia: float, ib: float) -> bool:
        r = self.cfg.r_a2
        (ha, hb), H = self.measure(self.x.tolist())
        na, nb = ia - ha, ib - hb
        PHt = self.P @ H.T
        (s00, s01), (s10, s11) = (H @ PHt).tolist()
        s00 += r
        s11 += r
        s01 = 0.5 * (s01 + s10)
        det = s00 * s11 - s01 * s01
        if not (det > 0.0 and math.isfinite(det)):
            return self._diverged("innovation covariance not positive definite")
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        K = PHt @ np.array([[i00, i01], [i01, i11]])
        x = self.x + K @ np.array([na, nb])
        x[3] = _wrap(x[3])
        self.x = x
        A = self._eye - K @ H
        P = A @ self.P @ A.T + r * (K @ K.T)  # Joseph form: stays symmetric PSD under rounding
        self.P = 0.5 * (P + P.T)
        self._nis += self._nis_alpha * (na * (i00 * na + i01 * nb) + nb * (i01 * na + i11 * nb) - self._nis)
        return self._check()

    def _check(self) -> bool:
        c, x, P = self.cfg, self.x, self.P
        if not math.isfinite(float(x.sum() + P.sum())):
            return self._diverged("non-finite state or covariance")
        if abs(x[2]) > c.omega_max_rad_s:
            return self._diverged(f"speed {x[2]:.1f} rad/s beyond omega_max_rad_s")
        if self._nis > c.nis_limit:
            return self._diverged(f"averaged NIS {self._nis:.1f} above nis_limit")
        self._k += 1
        if P.diagonal().min() <= 0.0 or (self._k % 50 == 0 and not _is_pd(P)):
            return self._diverged("covariance lost positive definiteness")
        if not self._lock_ok():
            return self._diverged(self.last_reset_reason)
        return True

    def _lock_ok(self) -> bool:
        """Averaged agreement of speed magnitude and angle with the measured back-EMF."""
        c, e = self.cfg, self._emf
        mag = abs(e)
        if mag < c.lock_emf_min_v:
            return True
        w, th = self.x[2], self.x[3]
        wm = mag / (self._p * c.psi_wb)
        # expected EMF direction j sign(w) e^{j theta}; its cosine with e
        ce = (e.imag * math.cos(th) - e.real * math.sin(th)) / mag
        cos_err = ce if w >= 0.0 else -ce
        a = 1.0 / c.lock_window_steps
        self._lock_n += 1
        if self._lock_n == 1:
            self._lock_dw, self._lock_wm, self._lock_cos = wm - abs(w), wm, cos_err
        else:
            self._lock_dw += a * (wm - abs(w) - self._lock_dw)
            self._lock_wm += a * (wm - self._lock_wm)
            self._lock_cos += a * (cos_err - self._lock_cos)
        if self._lock_n < c.lock_window_steps:
            return True
        if abs(self._lock_dw) > c.lock_speed_tol_rel * self._lock_wm + c.lock_speed_tol_rad_s:
            self.last_reset_reason = (f"lost lock: speed {abs(w):.1f} rad/s vs back-EMF "
                                      f"{self._lock_wm:.1f} rad/s (averaged)")
            return False
        if self._lock_cos < c.lock_cos_min:
            self.last_reset_reason = f"lost lock: angle disagrees with back-EMF (mean cos {self._lock_cos:.2f})"
            return False
        return True

    def _diverged(self, reason: str) -> bool:
        """Reset, re-acquiring speed and angle from the measured back-EMF (see `acquire`)."""
        self.resets += 1
        v, t, e, e_prev = self._v_prev, self._t_prev, self._emf, self._emf_prev
        omega, theta = self.acquire(e_prev, e)
        self.reset(omega, theta)
        self._v_prev, self._t_prev, self._emf, self._emf_prev = v, t, e, e_prev
        self.last_reset_reason = reason
        return False

    def acquire(self, e_prev: complex, e: complex) -> tuple[float, float]:
        """Speed and angle from two consecutive back-EMF vectors e = v - Rs i = j w_e psi e^{j theta}:
        |w| = |e| / (p psi), direction from the EMF's rotation between the samples (unambiguous below
        the 100 Hz aliasing limit), theta = arg(e) -+ pi/2. Below `acquire_emf_min_v` the rotor is
        taken as at rest with the configured initial angle."""
        c = self.cfg
        if abs(e) < c.acquire_emf_min_v or abs(e_prev) < c.acquire_emf_min_v:
            return c.omega0_rad_s, c.theta0_rad
        sign = 1.0 if (e * e_prev.conjugate()).imag >= 0.0 else -1.0
        omega = sign * abs(e) / (self._p * c.psi_wb)
        omega = max(-c.omega_max_rad_s, min(c.omega_max_rad_s, omega))
        return omega, cmath.phase(e) - sign * 0.5 * math.pi


def make_default(config: str | Path | None = None, **options) -> EKF:
    """The EKF with the shipped tuned configuration (ekf/default_config.json), options override fields."""
    cfg = load_config(config)
    if options:
        cfg = cfg.with_overrides(**options)
    return EKF(cfg)
