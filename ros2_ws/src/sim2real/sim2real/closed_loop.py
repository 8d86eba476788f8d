"""Closed-loop (reference-through-controller) replay: the q current each model needs to follow the
recorded motion under the simulated speed controller, against the measured q current.

The voltage replay (effects_fit's current channel) cannot see a missing load torque: the logged
voltage already contains whatever current the real drive pushed. Driving the *recorded reference*
through the simulator's speed PI (`bldc_sim.simulate`, the full cascade: speed PI 1 kHz with current
limit and conditional-integration anti-windup, dq current PIs at the PWM rate, exact electrical step,
mechanics at 10 kHz) with a model's calibrated Rs, Ls, psi, J and the model's fitted effects does:
a model without the friction the real motor has needs less q current at the same speed, and
`measured iq - simulated iq` shows it (Tc / kt of steady current for a Coulomb friction).

Per recording, identified once and used for every model alike:

* the speed PI gains from the recording itself: the PI's increment form
  d iq = Kp d e + Ki e ts (e = r - w, trapezoid) on consecutive valid samples below the current limit
  (the integrator runs there) and not across a reference change, least squares (Kp comes out within
  a few % of the simulator's; Ki is poorly determined - it hardly matters for the steady q current -
  and floored at 1e-3 Kp);
* the current limit: the level at which the measured |iq| plateaus (median of the top 0.2 % (at
  least 3) of the valid samples' |iq|, i.e. the samples held at the limit after a speed step);
* the reference: the logged `r` at 100 Hz, held onto the 1 kHz speed loop; logging glitches (the lab
  files have a few samples at ~4900 rpm, beyond any speed the run reaches) are replaced by the
  previous value. A step's timing is only known to within its 10 ms sample, and a few ms of error
  put a large transient difference into the q current right after every step (85 % of the replay's
  floor on a clean simulated motor): each step is timed by replaying the calibrated baseline with
  all steps moved 0..9 ms earlier (ten motors of one batch) and taking, per step, the shift that
  best matches the measured q current over the 0.3 s after it (floor 5 -> ~2 mA);
* the initial angle: the first logged angle; the motor starts at rest with the integrators empty.

All (recording, model) pairs of a diagnosis are motors of one `simulate` call (the simulator is
vectorised over motors: one call costs about the same as one motor). A recording without an `r`
column gets no closed-loop residual (None).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from bldc_core.params import SimParams
from bldc_core.units import RAD_S_PER_RPM
from bldc_sim.effects import Effects
from bldc_sim.simulate import simulate

from .effects_fit import ELECTRICAL, MECHANICAL, NOMINAL, Model

LIBRARY = set(ELECTRICAL) | set(MECHANICAL)
I_MAX_FLOOR_A = 0.1
KI_FLOOR = 1e-3   # 1/s: floor of Ki / Kp (an integral time of 1000 s: practically P only)


def clean_reference(r_rpm, w_rad_s) -> np.ndarray:
    """The logged reference with logging glitches (far beyond any speed the run reaches) held over."""
    r = np.asarray(r_rpm, float).copy()
    w_max = float(np.max(np.abs(w_rad_s))) / RAD_S_PER_RPM if len(w_rad_s) else 0.0
    bad = ~np.isfinite(r) | (np.abs(r) > 1.5 * w_max + 100.0)
    if bad.all():
        return np.zeros_like(r)
    for k in np.flatnonzero(bad):
        r[k] = r[k - 1] if k > 0 else 0.0
    return r


def estimate_i_max(s) -> float:
    a = np.abs(s.i.imag[s.valid])
    if a.size < 20:
        return float(NOMINAL.speed_pi.i_max_a)
    top = np.sort(a)[-max(3, int(0.002 * a.size)):]
    return max(I_MAX_FLOOR_A, float(np.median(top)))


def identify_speed_pi(s, r_rpm, i_max: float):
    """Kp (A per rad/s) and Ki (A per rad) of the drive's speed PI from the recording."""
    e = np.asarray(r_rpm, float) * RAD_S_PER_RPM - s.we / s.pole_pairs
    iq = s.i.imag
    lim = 0.9 * i_max
    ok = s.valid[1:] & s.valid[:-1] & (np.abs(iq[1:]) < lim) & (np.abs(iq[:-1]) < lim)
    # not across a reference change: the step's timing inside the 10 ms interval is unknown and the
    # loop has already answered part of it by the next snapshot (biases Kp towards zero)
    dr = np.abs(np.diff(np.asarray(r_rpm, float))) > 0
    ok &= ~dr & ~np.r_[False, dr[:-1]]
    kp0, ki0 = float(NOMINAL.speed_pi.kp_a_per_rad_s), float(NOMINAL.speed_pi.ki_a_per_rad)
    if ok.sum() < 20:
        return kp0, ki0
    A = np.c_[np.diff(e), 0.5 * (e[1:] + e[:-1]) * s.ts][ok]
    x, *_ = np.linalg.lstsq(A, np.diff(iq)[ok], rcond=None)
    kp, ki = float(x[0]), float(x[1])
    if not (kp > 0 and np.isfinite(kp)):
        kp = kp0
    if not (ki > KI_FLOOR * kp and np.isfinite(ki)):
        ki = KI_FLOOR * kp   # the simulator needs Ki > 0; the steady q current does not depend on it
    return kp, ki


def loop_setup(s) -> dict | None:
    """What the closed-loop replay of recording s needs (None without a logged reference)."""
    r = s.meta.get("r_rpm")
    if r is None or len(r) != len(s):
        return None
    if "loop" not in s.meta:
        r = clean_reference(r, s.we / s.pole_pairs)
        i_max = estimate_i_max(s)
        kp, ki = identify_speed_pi(s, r, i_max)
        s.meta["loop"] = {"r_rpm": r, "kp_a_per_rad_s": kp, "ki_a_per_rad": ki, "i_max_a": i_max,
                          "theta0_rad": float(s.theta[0])}
    return s.meta["loop"]


STEP_WINDOW = 30   # samples after a reference step that time it


def _params(rows):
    """SimParams for motors given as (Rs, Ls, psi, J, Kp, Ki, Imax)."""
    a = np.array(rows, float).reshape(-1, 7)
    # the simulator needs positive data; a weakly identified fitted value (Ls at 100 Hz can come out
    # near zero or negative) is clamped to a physical band around nominal for the replay (Ls, Rs
    # hardly change the q current the speed loop asks for; the drive's current PI stays stable)
    m0 = NOMINAL.motor
    for c, (lo, hi) in enumerate([(0.2 * m0.rs_ohm, 5 * m0.rs_ohm), (0.5 * m0.ls_h, 2 * m0.ls_h),
                                  (0.3 * m0.psi_wb, 3 * m0.psi_wb),
                                  (0.1 * NOMINAL.j_total_kgm2, 10 * NOMINAL.j_total_kgm2)]):
        a[:, c] = np.clip(np.nan_to_num(a[:, c], nan=(lo * hi) ** 0.5), lo, hi)
    n = len(a)
    jt = a[:, 3]
    motor = replace(NOMINAL.motor, rs_ohm=a[:, 0], ls_h=a[:, 1], psi_wb=a[:, 2], jm_kgm2=0.5 * jt,
                    bm_nms=np.full(n, NOMINAL.motor.bm_nms))
    return SimParams(motor=motor, load=replace(NOMINAL.load, jd_kgm2=0.5 * jt),
                     speed_pi=replace(NOMINAL.speed_pi, kp_a_per_rad_s=a[:, 4], ki_a_per_rad=a[:, 5], i_max_a=a[:, 6]),
                     current_pi=NOMINAL.current_pi, drive=NOMINAL.drive)


def _ref_1k(r_100, shifts, dec):
    """The 100 Hz reference held onto the speed loop, each step moved shifts[k] ms earlier."""
    ref = np.repeat(r_100, dec)
    for k, d in shifts.items():
        if d > 0:
            ref[dec * k - d:dec * k] = r_100[k]
    return ref


def time_steps(items) -> None:
    """items: [(Signals, j_kgm2, Model)] - one per recording, the calibrated baseline. Sets
    meta['loop']['r_1k'] (the reference at 1 kHz with each step timed) and ['step_shift_ms']."""
    dec = int(round(0.01 / float(NOMINAL.speed_pi.ts_s)))
    items = [(s, j, m, loop_setup(s)) for s, j, m in items]
    items = [x for x in items if x[3] is not None and "r_1k" not in x[3]]
    if not items:
        return
    n_log = max(len(s) for s, *_ in items)
    rows, refs, th0, effs = [], [], [], []
    for s, j, m, ls in items:
        r = ls["r_rpm"]
        steps = np.flatnonzero(np.diff(r) != 0) + 1
        for d in range(dec):
            rr = _ref_1k(r, {int(k): d for k in steps}, dec)
            refs.append(np.r_[rr, np.full(dec * n_log - len(rr), rr[-1])])
            rows.append((m.rs, m.ls, m.psi, j, ls["kp_a_per_rad_s"], ls["ki_a_per_rad"], ls["i_max_a"]))
            th0.append(ls["theta0_rad"])
            effs.append(model_effects(m))
    res = simulate(_params(rows), np.array(refs), _effects(effs), seed=0, theta0_rad=np.array(th0))
    iq = res.log_100hz["iq"]
    for i, (s, j, m, ls) in enumerate(items):
        r = ls["r_rpm"]
        steps = np.flatnonzero(np.diff(r) != 0) + 1
        e2 = (s.i.imag[None, :] - iq[i * dec:(i + 1) * dec, :len(s)]) ** 2
        e2 = np.where(s.valid[None, :], e2, 0.0)
        shifts = {}
        for q, k in enumerate(steps):
            hi = min(k + STEP_WINDOW, steps[q + 1] if q + 1 < len(steps) else len(s))
            shifts[int(k)] = int(np.argmin(e2[:, k:hi].sum(1)))
        ls["r_1k"] = _ref_1k(r, shifts, dec)
        ls["step_shift_ms"] = float(np.mean(list(shifts.values()))) if shifts else 0.0


def _effects(effs):
    d = Effects()
    kw = {f: np.array([e.get(f, getattr(d, f)) for e in effs], float)
          for f in set().union(*effs)} if any(effs) else {}
    return Effects(**kw)


def model_effects(m: Model) -> dict:
    """The model's fitted library effects as simulator Effects fields."""
    out = {}
    for e, d in m.physical().items():
        if e in LIBRARY:
            out.update(d)
    if "input_delay_s" in out:   # the simulator delays by whole PWM periods, forwards only
        out["input_delay_s"] = max(0.0, out["input_delay_s"])
    return out


def replay(jobs) -> list:
    """jobs: [(Signals, j_kgm2, Model)]. Returns per job the closed-loop q-current residual at the
    100 Hz samples, measured - simulated (NaN on invalid samples), or None where the recording has no
    reference. One `simulate` call for all jobs."""
    runs = [(k, s, j, m, loop_setup(s)) for k, (s, j, m) in enumerate(jobs)]
    runs = [x for x in runs if x[4] is not None]
    out = [None] * len(jobs)
    if not runs:
        return out
    n = len(runs)
    dec = int(round(0.01 / float(NOMINAL.speed_pi.ts_s)))
    n_log = max(len(s) for _, s, _, _, _ in runs)
    ref = np.empty((n, n_log * dec))
    for i, (_, s, _, _, ls) in enumerate(runs):
        rr = ls["r_1k"] if "r_1k" in ls else np.repeat(ls["r_rpm"], dec)
        ref[i] = np.r_[rr, np.full(dec * n_log - len(rr), rr[-1])]
    rows = [(m.rs, m.ls, m.psi, j, ls["kp_a_per_rad_s"], ls["ki_a_per_rad"], ls["i_max_a"]) for _, _, j, m, ls in runs]
    fx = _effects([model_effects(x[3]) for x in runs])
    res = simulate(_params(rows), ref, fx, seed=0, theta0_rad=np.array([x[4]["theta0_rad"] for x in runs]))
    iq_sim = res.log_100hz["iq"]
    for i, (k, s, _, _, _) in enumerate(runs):
        e = s.i.imag - iq_sim[i, :len(s)]
        out[k] = np.where(s.valid, e, np.nan)
    return out


def attach(problems_models) -> None:
    """Closed-loop replay of every (Problem, Model) pair given, one simulate call; the residuals land
    in each problem's cache, where Problem.residuals picks them up."""
    # time the reference steps of each recording once, with its problem's calibrated baseline
    timing, seen_s = [], set()
    for p, _ in problems_models:
        if p.base_model is None:
            continue
        for r, s in enumerate(p.sigs):
            if id(s) not in seen_s:
                seen_s.add(id(s))
                timing.append((s, p.base_model.j[r], p.base_model))
    time_steps(timing)
    jobs, keys, seen = [], [], set()
    for p, m in problems_models:
        if id(m) in p.loop_cache or (id(p), id(m)) in seen:
            continue
        seen.add((id(p), id(m)))
        for r, s in enumerate(p.sigs):
            j = m.j[r] if r < len(m.j) else NOMINAL.j_total_kgm2
            jobs.append((s, j, m))
            keys.append((p, m, r))
    if not jobs:
        return
    res = replay(jobs)
    for (p, m, r), e in zip(keys, res):
        p.loop_cache.setdefault(id(m), [None] * len(p.sigs))[r] = e
        p.loop_models[id(m)] = m   # keep the model alive while its id keys the cache
