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
