"""Calibration of the EKF: motor parameters from recorded runs, then Q / P0 by optimisation.

1. Motor identification (`identify_motor`), with the encoder as the reference:
   * electrical (Rs, Ls, psi): least squares on the *voltage replay* of the PMSM voltage equation in
     the encoder's rotor frame, v_dq = Rs i_dq + Ls (di_dq/dt + j w_e i_dq) + j w_e psi. The recorded
     currents and encoder speed are replayed through the model and the predicted voltage is fitted
     to the recorded voltage command. The voltage is the noisy signal (the current loop's PI output
     jitters by +-0.4 V between samples while the current barely moves), so it is the regressand;
     a soft-L1 loss keeps speed-step transients from dominating. `replay_currents` does the converse
     check (recorded voltage -> simulated currents) with the filter's own discretisation.
   * mechanical (J, B, Coulomb): least squares on the integrated torque balance
     J (w[k+N] - w[k]) = sum(kt iq - B w - Tc sgn w) T over windows of N samples.
2. Noise tuning (`tune`): Optuna TPE over log10 of q_id, q_iq, q_omega, q_theta and the P0
   diagonal (R fixed: only the ratios matter), minimising the speed RMSE (first 2000 samples, the
   paper's score) on the validation recording -- the only real run allowed to steer choices -- plus
   (a) fresh filters started at 18 points inside that run (motor spinning: acquire and hold lock),
   (b) a penalty per divergence reset, and (c) simulated runs of the *identified* motor with
   lab-like start-ups from rest (`simulated_experiments`), the transient the validation run lacks.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, replace

import numpy as np

from bldc_core.estimator import Sample
from bldc_core.metrics import PAPER_WINDOW
from bldc_core.units import RAD_S_PER_RPM, RPM_PER_RAD_S

from bldc_sim.identify import identify_motor as _identify_motor

from .filter import EKF, EKFConfig


def replay_currents(rec, rs_ohm: float, ls_h: float, psi_wb: float, pole_pairs: int = 7,
                    ts_s: float = 0.01, hold: str = "foh") -> dict:
    """Voltage replay: recorded voltage + encoder speed/angle through the filter's exact electrical
    discretisation, open loop from the first measured current. Returns the simulated currents and
    their RMS error against the recorded ones (A)."""
    cfg = EKFConfig(rs_ohm=rs_ohm, ls_h=ls_h, psi_wb=psi_wb, pole_pairs=pole_pairs, ts_s=ts_s, input_hold=hold)
    ekf = EKF(cfg)
    th = np.asarray(rec["theta_e"], float)
    w = np.asarray(rec["omega"], float) * RAD_S_PER_RPM
    vab = np.asarray(rec["va"]) + 1j * np.asarray(rec["vb"])
    iab = np.asarray(rec["ia"]) + 1j * np.asarray(rec["ib"])
    i_dq = iab[0] * np.exp(-1j * th[0])
    sim = np.empty(len(th), complex)
    sim[0] = iab[0]
    for k in range(1, len(th)):
        x = np.array([i_dq.real, i_dq.imag, w[k - 1], th[k - 1]])
        xn, _ = ekf.predict_state(x, vab[k - 1], vab[k])
        i_dq = complex(xn[0], xn[1]) * np.exp(1j * (xn[3] - th[k]))  # re-align to the encoder angle
        sim[k] = i_dq * np.exp(1j * th[k])
    err = sim - iab
    return {"i_sim": sim, "current_rms_error_a": float(np.sqrt(np.mean(np.abs(err) ** 2))),
            "current_rms_a": float(np.sqrt(np.mean(np.abs(iab) ** 2)))}


def identify_motor(recs, pole_pairs: int = 7) -> dict:
    """bldc_sim.identify.identify_motor plus the current replay through the filter's discretisation."""
    recs = list(recs)
    out = _identify_motor(recs, pole_pairs)
    p = out["params"]
    rep = [replay_currents(r, p["rs_ohm"], p["ls_h"], p["psi_wb"], pole_pairs) for r in recs]
    out["replay"] = [{"current_rms_error_a": r["current_rms_error_a"], "current_rms_a": r["current_rms_a"]} for r in rep]
    return out


# --- evaluation and tuning -----------------------------------------------------------------------------

def _samples(rec):
    return [Sample(*x) for x in zip(*(np.asarray(rec[c], float).tolist() for c in ("t", "va", "vb", "ia", "ib")))]


def run_rpm(cfg: EKFConfig, samples, acquire: bool = True) -> tuple[np.ndarray, int]:
    """Run a fresh filter over prepared samples; estimate in rpm and the number of divergence resets.
    acquire=False starts from the configured state without the back-EMF acquisition."""
    ekf = EKF(cfg)
    if not acquire:
        ekf.reset(cfg.omega0_rad_s, cfg.theta0_rad)
    out = np.empty(len(samples))
    for k, s in enumerate(samples):
        out[k] = ekf.step(s).omega_rad_s
    return out * RPM_PER_RAD_S, ekf.resets


def rmse_rpm(cfg: EKFConfig, rec, window: int = PAPER_WINDOW, samples=None) -> float:
    est, _ = run_rpm(cfg, samples if samples is not None else _samples(rec))
    e = est[:window] - np.asarray(rec["omega"], float)[:window]
    return float(np.sqrt(np.mean(e ** 2))) if np.all(np.isfinite(e)) else float("inf")


#: log10 search ranges of the tuned noise fields
TUNE_SPACE = {"q_id_a2": (-4.0, 1.0), "q_iq_a2": (-4.0, 1.0), "q_omega_rad2_s2": (-3.0, 2.0),
              "q_theta_rad2": (-6.0, -1.0), "p0_omega_rad2_s2": (0.0, 5.0), "p0_theta_rad2": (-1.0, 1.0)}
FIXED_R_A2 = 1e-2  # only the ratios Q/R, P0/R matter to the gain; R is fixed and Q, P0 tuned


#: restart points of the robustness term (every second of the validation run) and its windows
RESTARTS = tuple(range(100, 1900, 100))
RESTART_SETTLE = 100  # samples allowed for re-acquisition (1 s), not scored
RESTART_SCORED = 200  # samples scored after that (2 s)


RESET_PENALTY_RPM = 5.0  # objective cost of one divergence reset


def tuning_objective(cfg: EKFConfig, rec, samples=None, restarts=RESTARTS, restart_weight: float = 0.5,
                     reset_penalty: float = RESET_PENALTY_RPM) -> dict:
    """RMSE over the paper's window, plus `restart_weight` x the mean RMSE of a fresh filter started
    at each index in `restarts` (a spinning motor: it must acquire and then hold the lock), scored
    from RESTART_SETTLE to RESTART_SETTLE + RESTART_SCORED samples after the start, plus
    `reset_penalty` per divergence reset (the filter should track without its safety net)."""
    samples = samples if samples is not None else _samples(rec)
    w = np.asarray(rec["omega"], float)
    est, resets = run_rpm(cfg, samples)
    e = est[:PAPER_WINDOW] - w[:PAPER_WINDOW]
    main = float(np.sqrt(np.mean(e ** 2))) if np.all(np.isfinite(e)) else 1e4
    rs = []
    n = RESTART_SETTLE + RESTART_SCORED
    for k0 in (k for k in restarts if k + n <= len(samples)):
        seg, r = run_rpm(cfg, samples[k0:k0 + n])
        resets += r
        e = seg[RESTART_SETTLE:] - w[k0 + RESTART_SETTLE:k0 + n]
        rs.append(float(np.sqrt(np.mean(e ** 2))) if e.size and np.all(np.isfinite(e)) else 1e4)
    rest = float(np.mean(rs)) if rs else 0.0
    return {"objective": main + restart_weight * rest + reset_penalty * resets, "rmse_rpm": main,
            "restart_rmse_rpm": rest, "resets": resets}


def simulated_experiments(params: dict, n: int = 2, duration_s: float = 20.0, seed: int = 0,
                          voltage_noise_v: float = 0.37, current_noise_a: float = 0.01) -> list:
    """Closed-loop runs of the *identified* motor in bldc_sim, shaped like the lab's runs (at rest,
    then random steps 50-400 rpm held 3-5 s, 3 rpm encoder), with the logged-voltage jitter measured
    by the calibration. They add what the one validation run lacks -- fast start-ups from rest -- to
    the tuning set without looking at any test file."""
    try:
        from bldc_sim import Effects, simulate
        from bldc_sim.profiles import random_steps
    except ModuleNotFoundError as exc:
        raise ValueError("simulated tuning experiments need the bldc_sim package (bldc_sim_node)") from exc
    from bldc_core.params import params_from_mapping

    p = params_from_mapping({"motor.rs_ohm": params["rs_ohm"], "motor.ls_h": params["ls_h"],
                             "motor.psi_wb": params["psi_wb"]})
    ref = random_steps(n, np.random.default_rng(seed), duration_s=duration_s)
    fx = Effects(coulomb_nm=float(params.get("coulomb_nm", 0.0)), voltage_noise_v=voltage_noise_v,
                 current_noise_a=current_noise_a)
    res = simulate(p, ref, fx, seed=seed)
    return [res.recording(k, name=f"sim_tuning_{k}") for k in range(n)]


def tune(base: EKFConfig, rec, n_trials: int = 200, seed: int = 0, space: dict | None = None,
         timeout_s: float | None = None, restart_weight: float = 0.5, restarts=RESTARTS, sims=(),
         sim_weight: float = 0.5, log=None) -> dict:
    """Optuna TPE over log10 of the noise fields in `space` on the validation run `rec` (objective
    `tuning_objective`), plus `sim_weight` x the mean RMSE on the simulated experiments `sims`."""
    import optuna

    space = dict(space or TUNE_SPACE)
    samples = _samples(rec)
    sims = [(r, _samples(r)) for r in sims]
    base = replace(base, r_a2=FIXED_R_A2)
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    def cfg_of(params):
        return replace(base, **{k: 10.0 ** v for k, v in params.items()})

    def objective(trial):
        params = {k: trial.suggest_float(k, lo, hi) for k, (lo, hi) in space.items()}
        cfg = cfg_of(params)
        res = tuning_objective(cfg, rec, samples, restarts=restarts, restart_weight=restart_weight)
        if sims:
            sim_rmse, sim_resets = [], 0
            for r, ss in sims:
                est, n_res = run_rpm(cfg, ss)
                e = est[:PAPER_WINDOW] - np.asarray(r["omega"], float)[:PAPER_WINDOW]
                sim_rmse.append(float(np.sqrt(np.mean(e ** 2))) if np.all(np.isfinite(e)) else 1e4)
                sim_resets += n_res
            res["sim_rmse_rpm"] = float(np.mean(sim_rmse))
            res["sim_resets"] = sim_resets
            res["objective"] += sim_weight * res["sim_rmse_rpm"] + RESET_PENALTY_RPM * sim_resets
        for k, v in res.items():
            trial.set_user_attr(k, v)
        return res["objective"]

    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
    # start from the base configuration, so the tuned result is never worse than it
    study.enqueue_trial({k: float(np.clip(math.log10(getattr(base, k)), *space[k])) for k in space})
    t0 = time.time()

    def cb(study, trial):
        if log is not None:
            log(f"trial {trial.number}: objective {trial.value:.2f} (best {study.best_value:.2f})")
    study.optimize(objective, n_trials=n_trials, timeout=timeout_s, callbacks=[cb])
    best = cfg_of(study.best_params)
    return {"config": best, "best": dict(study.best_trial.user_attrs), "n_trials": len(study.trials),
            "wall_s": round(time.time() - t0, 1), "best_log10": study.best_params}


def config_dict(cfg: EKFConfig) -> dict:
    return asdict(cfg)
