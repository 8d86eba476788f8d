"""Closed-loop PMSM + cascade FOC, vectorised over motors, looped over time.

Plant: surface PMSM in the rotor dq frame (Ld = Lq = Ls), amplitude-invariant Clarke, Te = 1.5 p psi iq.
The electrical part is integrated exactly for a frozen speed over each PWM period (complex
exponential), so it stays stable at any speed; the mechanical part is semi-implicit Euler at the
same 10 kHz rate. Control (as in the paper's Simulink model and ST MCSDK): speed PI at 1 kHz with
current limit and conditional-integration anti-windup, dq current PIs at the PWM rate designed on the
nominal motor, SVM voltage limit Vdc/sqrt(3) with back-calculated integrators, average inverter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bldc_core.params import SimParams
from bldc_core.recording import Recording
from bldc_core.units import RAD_S_PER_RPM, RPM_PER_RAD_S

from .effects import Effects

LOG_COLUMNS = ("t", "ia", "ib", "va", "vb", "theta_e", "omega", "r", "id", "iq", "vd", "vq")


@dataclass
class SimResult:
    """Logged signals, each (n_motors, n_samples), in the lab CSV's columns and units."""

    log_100hz: dict[str, np.ndarray]
    log_1khz: dict[str, np.ndarray] | None = None
    omega_true_rad_s: np.ndarray | None = None  # unquantised shaft speed at 100 Hz
    meta: dict = field(default_factory=dict)

    def recording(self, k: int = 0, rate: str = "100hz", name: str = "sim") -> Recording:
        log = self.log_100hz if rate == "100hz" else self.log_1khz
        return Recording({c: v[k].copy() for c, v in log.items()}, name=name, meta=dict(self.meta))


def electrical_step(i_dq, v_dq, we, rs, ls, psi, dt):
    """Rotor-frame current after dt with v_dq and the electrical speed we held: the exact solution of
    Ls di/dt = v - Rs i - j we Ls i - j we psi (stable at any speed and step)."""
    a = -rs / ls - 1j * we
    ea_dt = np.exp(a * dt)
    return ea_dt * i_dq + (ea_dt - 1.0) / a * ((v_dq - 1j * we * psi) / ls)


class ClosedLoop:
    """The drive + motor state of a batch of n motors, advanced one speed-loop period (1 ms) per `step`.

    `simulate()` loops it offline; the sim node steps it in real time with n = 1.
    """

    def __init__(self, params: SimParams, effects: Effects | None = None, n: int | None = None,
                 seed: int = 0, theta0_rad=None):
        params.validate()
        n = n or params.batch_size()
        self.n = n
        p = params.broadcast(n)
        fx = (effects or Effects()).broadcast(n)
        self.effects = fx
        self.rng = np.random.default_rng(seed)
        self.dt = float(np.asarray(params.current_pi.ts_s).ravel()[0])
        self.ts_speed = float(np.asarray(params.speed_pi.ts_s).ravel()[0])
        self.sub = int(round(self.ts_speed / self.dt))
        self.pp = pp = params.motor.pole_pairs
        # true plant (nominal data x parameter-mismatch effect)
        self.rs = p.motor.rs_ohm * fx.rs_scale
        self.ls = p.motor.ls_h * fx.ls_scale
        self.psi = p.motor.psi_wb * fx.psi_scale
        self.jt = (p.motor.jm_kgm2 + p.load.jd_kgm2) * fx.j_scale
        self.b_tot = p.motor.bm_nms + fx.viscous_nms
        self.kt = 1.5 * pp * self.psi
        # controllers
        self.kp_w, self.ki_w, self.i_max = p.speed_pi.kp_a_per_rad_s, p.speed_pi.ki_a_per_rad, p.speed_pi.i_max_a
        self.kp_i, self.ki_i = p.current_pi.kp_v_per_a, p.current_pi.ki_v_per_as
        self.v_max = p.drive.v_max_v
        self.gain_err = bool(np.any(fx.current_gain_alpha != 1) or np.any(fx.current_gain_beta != 1))
        self.off_ab = fx.current_offset_alpha_a + 1j * fx.current_offset_beta_a
        self.rot_off = np.exp(1j * fx.angle_offset_rad)
        self.delay_steps = np.rint(fx.input_delay_s / self.dt).astype(int)
        self.d_max = int(self.delay_steps.max()) if n else 0
        self.vbuf = np.zeros((self.d_max + 1, n), dtype=complex)  # ring buffer of voltage commands
        self.vptr = 0
        self.cols = np.arange(n)
        self.any_dead = bool(np.any(fx.dead_time_v > 0))
        self.any_cog = bool(np.any(fx.cogging_nm != 0))
        self.any_coul = bool(np.any(fx.coulomb_nm != 0))
        # states
        self.i_dq = np.zeros(n, dtype=complex)
        self.omega = np.zeros(n)
        th = self.rng.uniform(0, 2 * np.pi, n) if theta0_rad is None else np.broadcast_to(theta0_rad, (n,))
        self.theta_m = np.asarray(th, float) / pp
        self.integ_w = np.zeros(n)
        self.integ_i = np.zeros(n, dtype=complex)
        self.iq_ref = np.zeros(n)
        self.v_ab_cmd = np.zeros(n, dtype=complex)
        self.any_trip = bool(np.any(fx.trip_rate_hz > 0))
        self.trip_left = np.zeros(n, dtype=int)  # speed-loop periods left in the current trip
        self.omega_reading = self.omega.copy()    # the drive's speed reading (frozen during a trip)
        self.k = 0

    def _measured(self, i_dq_now, rot_e):
        i_ab = i_dq_now * rot_e
        if self.gain_err:
            i_ab = self.effects.current_gain_alpha * i_ab.real + 1j * self.effects.current_gain_beta * i_ab.imag
        return i_ab + self.off_ab

    def observe(self, ref_rpm) -> dict:
        """What the drive logs now, in the lab CSV's columns (noise-free; see `_finish_logs`)."""
        rot_e = np.exp(1j * self.pp * self.theta_m)
        i_ab_m = self._measured(self.i_dq, rot_e)
        rot_m = rot_e * self.rot_off
        i_dq_m = i_ab_m / rot_m
        v_dq_cmd = self.v_ab_cmd / rot_m
        return dict(t=self.k * self.ts_speed, ia=i_ab_m.real, ib=i_ab_m.imag, va=self.v_ab_cmd.real,
                    vb=self.v_ab_cmd.imag, theta_e=np.angle(rot_m) % (2 * np.pi),
                    omega=(self.omega_reading if self.any_trip else self.omega) * RPM_PER_RAD_S, r=ref_rpm, id=i_dq_m.real, iq=i_dq_m.imag,
                    vd=v_dq_cmd.real, vq=v_dq_cmd.imag)

    def step(self, ref_rad_s) -> None:
        """Advance one speed-loop period with the given speed reference (rad/s, per motor or scalar)."""
        fx, dt, pp = self.effects, self.dt, self.pp
        tripped = None
        if self.any_trip:
            start = (self.trip_left == 0) & (self.rng.random(self.n) < fx.trip_rate_hz * self.ts_speed)
            dur = fx.trip_duration_s * self.rng.uniform(0.5, 1.5, self.n) / self.ts_speed
            self.trip_left = np.where(start, np.maximum(1, dur.astype(int)), np.maximum(0, self.trip_left - 1))
            tripped = self.trip_left > 0
            self.omega_reading = np.where(tripped, self.omega_reading, self.omega)
            self.integ_w = np.where(tripped, 0.0, self.integ_w)
            self.integ_i = np.where(tripped, 0.0, self.integ_i)
        # --- speed loop (1 kHz) on the encoder speed, conditional-integration anti-windup
        err_w = ref_rad_s - self.omega
        u = self.kp_w * err_w + self.integ_w
        self.iq_ref = iq_ref = np.clip(u, -self.i_max, self.i_max)
        unsat = (u == iq_ref) | (np.sign(err_w) != np.sign(u))
        self.integ_w = self.integ_w + np.where(unsat, self.ki_w * self.ts_speed * err_w, 0.0)

        i_dq, omega, theta_m, integ_i = self.i_dq, self.omega, self.theta_m, self.integ_i
        kp_i, ki_i, v_max = self.kp_i, self.ki_i, self.v_max
        for _ in range(self.sub):
            rot_e = np.exp(1j * pp * theta_m)
            rot_m = rot_e * self.rot_off
            # --- current loop on the measured currents, in the drive's (encoder) frame
            i_dq_m = self._measured(i_dq, rot_e) / rot_m
            err_i = 1j * iq_ref - i_dq_m
            v_dq = kp_i * err_i + integ_i
            mag = np.abs(v_dq)
            over = mag > v_max
            if np.any(over):
                v_dq = v_dq * np.where(over, v_max / np.maximum(mag, 1e-12), 1.0)
                integ_i = np.where(over, v_dq - kp_i * err_i, integ_i + ki_i * dt * err_i)
            else:
                integ_i = integ_i + ki_i * dt * err_i
            v_ab_cmd = v_dq * rot_m
            # --- inverter: delay and dead-time
            if self.d_max:
                self.vptr = (self.vptr + 1) % (self.d_max + 1)
                self.vbuf[self.vptr] = v_ab_cmd
                v_ab = self.vbuf[(self.vptr - self.delay_steps) % (self.d_max + 1), self.cols]
            else:
                v_ab = v_ab_cmd
            if self.any_dead:
                i_ab = i_dq * rot_e
                ia = i_ab.real
                ib = -0.5 * ia + 0.8660254037844386 * i_ab.imag
                ic = -ia - ib
                ea, eb, ec = (-fx.dead_time_v * np.tanh(x / fx.dead_time_band_a) for x in (ia, ib, ic))
                v_ab = v_ab + ((2 * ea - eb - ec) / 3.0 + 1j * (eb - ec) / np.sqrt(3.0))
            # --- electrical plant, exact for frozen speed; the inverter holds v_ab while the rotor
            # turns, so the rotor-frame voltage is taken at the mid-step angle
            we = pp * omega
            i_dq = electrical_step(i_dq, v_ab / (rot_e * np.exp(0.5j * we * dt)), we, self.rs, self.ls, self.psi, dt)
            if tripped is not None:  # open phases: no current (back-EMF below the bus voltage)
                i_dq = np.where(tripped, 0.0, i_dq)
                v_ab_cmd = np.where(tripped, 0.0, v_ab_cmd)
                integ_i = np.where(tripped, 0.0, integ_i)
            # --- mechanics (semi-implicit Euler)
            torque = self.kt * i_dq.imag - self.b_tot * omega
            if self.any_coul:
                torque = torque - fx.coulomb_nm * np.tanh(omega / fx.coulomb_band_rad_s)
            if self.any_cog:
                torque = torque - fx.cogging_nm * np.sin(fx.cogging_periods * theta_m + fx.cogging_phase_rad)
            omega = omega + dt * torque / self.jt
            theta_m = theta_m + dt * omega
        self.i_dq, self.omega, self.theta_m, self.integ_i, self.v_ab_cmd = i_dq, omega, theta_m, integ_i, v_ab_cmd
        self.k += 1


def simulate(params: SimParams, ref_rpm: np.ndarray, effects: Effects | None = None, seed: int = 0,
             log_1khz: bool = False, theta0_rad=None) -> SimResult:
    """Run n motors (batch axis of params / ref_rpm) through the reference profile.

    ref_rpm: (n, K) at the 1 kHz speed-loop rate. Returns 100 Hz logs (and 1 kHz logs if asked).
    """
    ref_rpm = np.atleast_2d(np.asarray(ref_rpm, dtype=float))
    if not np.all(np.isfinite(ref_rpm)):
        bad = np.argwhere(~np.isfinite(ref_rpm))[0]
        raise ValueError(f"reference contains NaN/inf (motor {bad[0]}, step {bad[1]}); give finite speeds in rpm")
    n, k_steps = ref_rpm.shape
    plant = ClosedLoop(params, effects, n, seed, theta0_rad)
    dec_100 = int(round(0.01 / plant.ts_speed))
    n_log = (k_steps + dec_100 - 1) // dec_100
    out = {c: np.empty((n, n_log)) for c in LOG_COLUMNS}
    out1k = {c: np.empty((n, k_steps)) for c in LOG_COLUMNS} if log_1khz else None
    omega_true = np.empty((n, n_log))
    ref_rad_s = ref_rpm * RAD_S_PER_RPM
    for k in range(k_steps):
        if k % dec_100 == 0 or log_1khz:
            row = plant.observe(ref_rpm[:, k])
            if k % dec_100 == 0:
                j = k // dec_100
                for c in LOG_COLUMNS:
                    out[c][:, j] = row[c]
                omega_true[:, j] = plant.omega
            if log_1khz:
                for c in LOG_COLUMNS:
                    out1k[c][:, k] = row[c]
        plant.step(ref_rad_s[:, k])
    _finish_logs(out, plant.effects, plant.rng)
    if out1k is not None:
        _finish_logs(out1k, plant.effects, plant.rng)
    meta = {"effects": effects.active() if effects is not None else [], "seed": seed, "n": n}
    return SimResult(out, out1k, omega_true, meta)


def _finish_logs(log, fx: Effects, rng):
    """Log resolution and sensor noise, applied to what is logged (the control saw clean data)."""
    if np.any(fx.voltage_quant_v > 0):  # fixed-point Vqd: quantised in the drive's dq frame
        q = np.where(fx.voltage_quant_v > 0, fx.voltage_quant_v, 1.0)[:, None]
        rot = np.exp(1j * log["theta_e"])
        v = (log["va"] + 1j * log["vb"]) / rot
        vq = (np.floor(v.real / q) + 0.5) * q + 1j * (np.floor(v.imag / q) + 0.5) * q
        v = np.where(fx.voltage_quant_v[:, None] > 0, vq, v)
        log["vd"], log["vq"] = v.real, v.imag
        v = v * rot
        log["va"], log["vb"] = v.real, v.imag
    q = fx.encoder_quant_rpm[:, None]
    log["omega"] = np.where(q > 0, np.round(log["omega"] / np.where(q > 0, q, 1.0)) * q, log["omega"])
    for c, s in (("ia", fx.current_noise_a), ("ib", fx.current_noise_a),
                 ("va", fx.voltage_noise_v), ("vb", fx.voltage_noise_v)):
        if np.any(s > 0):
            log[c] = log[c] + s[:, None] * rng.standard_normal(log[c].shape)


def simulate_recordings(params: SimParams, ref_rpm: np.ndarray, effects: Effects | None = None,
                        seed: int = 0, name: str = "sim") -> list[Recording]:
    res = simulate(params, ref_rpm, effects, seed)
    return [res.recording(k, name=f"{name}_{k:04d}") for k in range(res.log_100hz["t"].shape[0])]
