"""Sim-to-sim generalisation: motors drawn from seeds the training never used, scored by speed band."""

from __future__ import annotations

import numpy as np

from bldc_core.params import MotorParams, sample_params
from bldc_core.units import alias_limit_rpm
from bldc_sim import simulate
from bldc_sim.dataset import EffectRanges, sample_effects
from bldc_sim.profiles import random_steps

from .infer import rollout

HELD_OUT_SEED = 987_654_321  # training uses data_seed (+ small offsets); this one is never used for training
VALIDATION_SEED = HELD_OUT_SEED + 1  # for choices after training (phase lock); never the test seed


def simulate_eval_set(n: int, high_speed: bool, effects: str = "lab", seed: int = HELD_OUT_SEED,
                      duration_s: float = 20.0):
    """Motors, random step profile and lab effects drawn from `seed`: (100 Hz log, true speed rpm, profile)."""
    rng = np.random.default_rng(seed)
    params = sample_params(n, rng)
    lo, hi = (250.0, 2500.0) if high_speed else (50.0, 400.0)
    ref = random_steps(n, rng, duration_s, lo, hi)
    eff = sample_effects(n, rng, EffectRanges.lab() if effects == "lab" else EffectRanges())
    res = simulate(params, ref, eff, seed=int(rng.integers(1 << 31)))
    return res.log_100hz, res.omega_true_rad_s * 60 / (2 * np.pi), f"random steps {lo:g}-{hi:g} rpm, {duration_s:g} s"


def sim_eval(model, norm, n: int = 200, high_speed: bool = False, effects: str = "lab", seed: int = HELD_OUT_SEED,
             duration_s: float = 20.0, lock=None) -> dict:
    log, truth, profile = simulate_eval_set(n, high_speed, effects, seed, duration_s)
    est = rollout(model, log["ia"], log["ib"], log["va"], log["vb"], norm, lock=lock)
    return score_eval(est, truth, high_speed) | {
        "n_motors": n, "profile": profile, "effects": effects, "seed": seed,
        "phase_lock": lock.to_dict() if lock is not None else None}


def score_eval(est, truth, high_speed: bool) -> dict:
    err = est - truth
    edges = [-np.inf, 50, 100, 200, 300, 430, 1000, 1500, 2000, 2500, np.inf] if high_speed else \
        [-np.inf, 50, 100, 200, 300, 430, np.inf]
    bands = {}
    for a, b in zip(edges[:-1], edges[1:]):
        m = (truth >= a) & (truth < b)
        if m.sum():
            bands[f"{a:g}..{b:g}"] = {"rmse_rpm": round(float(np.sqrt(np.mean(err[m] ** 2))), 2),
                                      "share_of_samples": round(float(m.mean()), 3)}
    per_motor = np.sqrt(np.mean(err ** 2, axis=1))
    # more than half a branch off: the estimate sits on a neighbouring alias branch
    wrong_branch = np.abs(err) > alias_limit_rpm(MotorParams.pole_pairs) if high_speed else np.zeros(err.shape, bool)
    return {"rmse_rpm": round(float(np.sqrt(np.mean(err ** 2))), 2),
            "median_abs_error_rpm": round(float(np.median(np.abs(err))), 2),
            "wrong_branch_share": round(float(wrong_branch.mean()), 5),
            "median_motor_rmse_rpm": round(float(np.median(per_motor)), 2),
            "p90_motor_rmse_rpm": round(float(np.percentile(per_motor, 90)), 2),
            "max_motor_rmse_rpm": round(float(per_motor.max()), 2), "by_speed_band": bands}
