"""Replay a recording through the simulator's plant: how well does the model explain the motor?

Voltage replay: the recorded voltage command, turned into the encoder's rotor frame (where it varies
slowly) and interpolated linearly between the 100 Hz samples, drives the simulator's exact electrical
step at `substeps` per sample with the encoder's speed; the simulated currents are compared with the
recorded ones. Speed replay: the mechanics J dw/dt = kt iq - B w - Tc sgn(w), driven by the
*recorded* q current, runs free from the first encoder speed (no feedback), so its error shows
whether J and the friction explain the speed changes (it drifts where they do not).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bldc_core.params import MotorParams
from bldc_core.units import RPM_PER_RAD_S

from .identify import dq_signals
from .simulate import electrical_step


@dataclass
class ReplayFit:
    current_rmse_a: float      # |i_sim - i_meas| over the samples (alpha-beta, = dq magnitude)
    current_rms_a: float       # RMS of the measured current, for scale
    id_rmse_a: float
    iq_rmse_a: float
    speed_rmse_rpm: float      # free-running mechanics vs encoder
    i_sim_dq: np.ndarray
    w_sim_rpm: np.ndarray


def voltage_replay(rec, motor: MotorParams, j_kgm2: float, b_nms: float = 0.0, coulomb_nm: float = 0.0,
                   substeps: int = 10, window: int | None = None) -> ReplayFit:
    n = len(rec) if window is None else min(window, len(rec))
    sig = dq_signals(rec, motor.pole_pairs)
    i_m, v_m, we = (sig[k][:n] for k in ("i", "v", "we"))
    ts = float(np.median(np.diff(np.asarray(rec["t"], float)[:n])))
    dt = ts / substeps
    i_sim = np.empty(n, complex)
    i_sim[0] = i_m[0]
    i = i_m[0]
    for k in range(n - 1):
        for s in range(substeps):
            a = (s + 0.5) / substeps
            i = electrical_step(i, (1 - a) * v_m[k] + a * v_m[k + 1], (1 - a) * we[k] + a * we[k + 1],
                                motor.rs_ohm, motor.ls_h, motor.psi_wb, dt)
        i_sim[k + 1] = i
    kt = 1.5 * motor.pole_pairs * motor.psi_wb
    w = np.empty(n)
    w[0] = we[0] / motor.pole_pairs
    for k in range(n - 1):
        torque = kt * i_m[k].imag - b_nms * w[k] - coulomb_nm * np.tanh(w[k] / 0.5)
        w[k + 1] = w[k] + ts * torque / j_kgm2
    err = i_sim - i_m
    w_rpm = w * RPM_PER_RAD_S
    return ReplayFit(float(np.sqrt(np.mean(np.abs(err) ** 2))), float(np.sqrt(np.mean(np.abs(i_m) ** 2))),
                     float(np.sqrt(np.mean(err.real ** 2))), float(np.sqrt(np.mean(err.imag ** 2))),
                     float(np.sqrt(np.mean((w_rpm - np.asarray(rec["omega"])[:n]) ** 2))), i_sim, w_rpm)


def voltage_residual(rec, motor: MotorParams, window: int | None = None) -> float:
    """RMS of v_dq - (Rs i + Ls di/dt + j we (Ls i + psi)) over the recording (V)."""
    sig = dq_signals(rec, motor.pole_pairs)
    n = len(sig["t"]) if window is None else min(window, len(sig["t"]))
    i, v, we, t = sig["i"][:n], sig["v"][:n], sig["we"][:n], sig["t"][:n]
    pred = motor.rs_ohm * i + motor.ls_h * np.gradient(i, t) + 1j * we * (motor.ls_h * i + motor.psi_wb)
    return float(np.sqrt(np.mean(np.abs(v - pred) ** 2)))


def validate(files, out_dir=None, window: int = 2000) -> dict:
    """Voltage replay of each recording at nominal parameters and after identification on that same
    recording (the paper's calibration); optional figure of the first file."""
    from bldc_core.params import SimParams
    from bldc_core.recording import load_recording

    from .identify import identify_motor

    nom = SimParams()
    out = {"window": window, "files": {}}
    figs = []
    for f in files:
        rec = load_recording(f)
        ident = identify_motor([rec])
        p = ident["params"]
        cal_motor = MotorParams(rs_ohm=p["rs_ohm"], ls_h=p["ls_h"], psi_wb=p["psi_wb"])
        a = voltage_replay(rec, nom.motor, nom.j_total_kgm2, window=window)
        b = voltage_replay(rec, cal_motor, p["j_kgm2"], p["b_nms"], p["coulomb_nm"], window=window)
        out["files"][Path(f).name] = {
            "identified": {k: float(f"{v:.4g}") for k, v in p.items()},
            "nominal": {"current_rmse_a": round(a.current_rmse_a, 4), "speed_rmse_rpm": round(a.speed_rmse_rpm, 1)},
            "calibrated": {"current_rmse_a": round(b.current_rmse_a, 4), "speed_rmse_rpm": round(b.speed_rmse_rpm, 1)},
            "current_rms_a": round(a.current_rms_a, 4),
            # current -> voltage direction (well conditioned at 100 Hz): v_dq predicted by the voltage
            # equation from the recorded currents and encoder speed, vs the recorded command
            "voltage_fit_rms_v": {"nominal": round(voltage_residual(rec, nom.motor, window), 3),
                                  "calibrated": round(voltage_residual(rec, cal_motor, window), 3)}}
        figs.append((Path(f).name, rec, a, b))
    if out_dir and figs:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        name, rec, a, b = figs[0]
        i_m = dq_signals(rec)["i"][:window]
        t = np.asarray(rec["t"])[:window]
        fig, ax = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
        ax[0].plot(t, i_m.imag, "k", lw=0.8, label="measured iq")
        ax[0].plot(t, b.i_sim_dq.imag, lw=0.8, label="replay, calibrated")
        ax[0].plot(t, a.i_sim_dq.imag, lw=0.6, alpha=0.6, label="replay, nominal")
        ax[0].set_ylim(-3, 3)
        ax[0].set_ylabel("iq (A)")
        ax[0].legend(fontsize=8, ncol=3)
        ax[1].plot(t, i_m.real, "k", lw=0.8, label="measured id")
        ax[1].plot(t, b.i_sim_dq.real, lw=0.8, label="replay, calibrated")
        ax[1].set_ylim(-3, 3)
        ax[1].set_ylabel("id (A)")
        ax[2].plot(t, np.asarray(rec["omega"])[:window], "k", lw=1, label="encoder")
        ax[2].plot(t, b.w_sim_rpm, lw=0.8, label="free-running mechanics, calibrated J, friction")
        ax[2].plot(t, a.w_sim_rpm, lw=0.6, alpha=0.6, label="nominal J")
        ax[2].set_ylim(-200, 600)
        ax[2].set_ylabel("rpm")
        ax[2].legend(fontsize=8)
        ax[2].set_xlabel("t (s)")
        ax[0].set_title(f"voltage replay of {name}")
        fig.tight_layout()
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        fig.savefig(Path(out_dir) / "sim_validation.png", dpi=90)
        plt.close(fig)
    return out
