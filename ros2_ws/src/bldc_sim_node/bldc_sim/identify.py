"""Motor identification from recorded runs, with the encoder as the reference (shared by the EKF's
calibration, the simulator's validation and the sim-to-real diagnosis).

* electrical (Rs, Ls, psi): least squares on the PMSM voltage equation in the encoder's rotor frame,
  v_dq = Rs i_dq + Ls (di_dq/dt + j w_e i_dq) + j w_e psi, recorded currents and encoder speed in,
  recorded voltage command as the regressand (it is the noisy signal); soft-L1 against transients.
* mechanical (J, B, Coulomb): least squares on the integrated torque balance
  J (w[k+N] - w[k]) = sum(kt iq - B w - Tc sgn w) T over windows of N samples.
"""

from __future__ import annotations

import numpy as np

from bldc_core.units import RAD_S_PER_RPM


# --- signals in the encoder frame -------------------------------------------------------------------

def dq_signals(rec, pole_pairs: int = 7) -> dict:
    """Rotor-frame currents/voltages from alpha-beta and the encoder angle; speeds in rad/s."""
    th = np.asarray(rec["theta_e"], float)
    rot = np.exp(-1j * th)
    i = (np.asarray(rec["ia"]) + 1j * np.asarray(rec["ib"])) * rot
    v = (np.asarray(rec["va"]) + 1j * np.asarray(rec["vb"])) * rot
    w = np.asarray(rec["omega"], float) * RAD_S_PER_RPM
    t = np.asarray(rec["t"], float)
    return {"t": t, "i": i, "v": v, "w": w, "we": pole_pairs * w, "theta": th}


def _didt(i, t):
    """Central difference of the rotor-frame current (one-sided at the ends)."""
    return np.gradient(i, t)


# --- electrical identification ------------------------------------------------------------------------

def identify_electrical(recs, pole_pairs: int = 7, use_didt: bool = False, loss: str = "linear",
                        f_scale_v: float = 0.3) -> dict:
    """Rs, Ls, psi by least squares on the voltage equation over one or more recordings."""
    from scipy.optimize import least_squares

    rows_d, rows_q, yd, yq = [], [], [], []
    for rec in recs:
        s = dq_signals(rec, pole_pairs)
        i, v, we = s["i"], s["v"], s["we"]
        di = _didt(i, s["t"]) if use_didt else np.zeros_like(i)
        # v_d = Rs i_d + Ls (di_d/dt - we i_q);  v_q = Rs i_q + Ls (di_q/dt + we i_d) + we psi
        rows_d.append(np.c_[i.real, di.real - we * i.imag, np.zeros_like(we)])
        rows_q.append(np.c_[i.imag, di.imag + we * i.real, we])
        yd.append(v.real)
        yq.append(v.imag)
    A = np.r_[np.concatenate(rows_d), np.concatenate(rows_q)]
    y = np.r_[np.concatenate(yd), np.concatenate(yq)]
    x_lin, *_ = np.linalg.lstsq(A, y, rcond=None)
    # parameters scaled to O(1) for the robust fit
    scale = np.array([1.0, 1e-3, 1e-2])
    res = least_squares(lambda z: A @ (z * scale) - y, np.maximum(x_lin / scale, 1e-3), loss=loss,
                        f_scale=f_scale_v, bounds=(1e-4, np.inf))
    x = res.x * scale
    resid = A @ x - y
    return {"rs_ohm": float(x[0]), "ls_h": float(x[1]), "psi_wb": float(x[2]),
            "linear_ls": {"rs_ohm": float(x_lin[0]), "ls_h": float(x_lin[1]), "psi_wb": float(x_lin[2])},
            "voltage_rms_residual_v": float(np.sqrt(np.mean(resid ** 2))), "n_samples": int(len(y) // 2)}


def identify_mechanical(recs, psi_wb: float, pole_pairs: int = 7, window: int = 10) -> dict:
    """J, B, Coulomb torque from J dw/dt = kt iq - B w - Tc sgn(w), integrated over `window` samples."""
    kt = 1.5 * pole_pairs * psi_wb
    A_all, y_all = [], []
    for rec in recs:
        s = dq_signals(rec, pole_pairs)
        w, t = s["w"], s["t"]
        T = np.r_[np.diff(t), np.median(np.diff(t))]

        def cum(x):
            return np.r_[0.0, np.cumsum(x * T)]
        ciq, cw, cs = cum(s["i"].imag * kt), cum(w), cum(np.sign(w))
        k = np.arange(0, len(w) - window)
        A_all.append(np.c_[w[k + window] - w[k], cw[k + window] - cw[k], cs[k + window] - cs[k]])
        y_all.append(ciq[k + window] - ciq[k])
    A, y = np.concatenate(A_all), np.concatenate(y_all)
    # torque impulse = J dw + B int w + Tc int sgn w  (linear in J, B, Tc)
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = A @ x - y
    return {"j_kgm2": float(x[0]), "b_nms": float(max(x[1], 0.0)), "coulomb_nm": float(max(x[2], 0.0)),
            "b_nms_raw": float(x[1]), "coulomb_nm_raw": float(x[2]),
            "impulse_rms_residual_nms": float(np.sqrt(np.mean(resid ** 2))), "window_samples": window}


def identify_motor(recs, pole_pairs: int = 7) -> dict:
    """Electrical then mechanical identification: {'params': {...}, 'electrical': ..., 'mechanical': ...}."""
    recs = list(recs)
    el = identify_electrical(recs, pole_pairs)
    me = identify_mechanical(recs, el["psi_wb"], pole_pairs)
    return {"params": {"rs_ohm": el["rs_ohm"], "ls_h": el["ls_h"], "psi_wb": el["psi_wb"],
                       "j_kgm2": me["j_kgm2"], "b_nms": me["b_nms"], "coulomb_nm": me["coulomb_nm"]},
            "electrical": el, "mechanical": me}
