"""Withheld-effect validation: simulated recordings with one hidden effect of the library switched on,
diagnosed blind and scored (`bldc bench diagnose`).

Each case is one simulated motor (nominal data with a few % nuisance error on Rs, Ls, psi, Jm and the
load disk; small sensor noise on the logs; the encoder's 3 rpm quantisation) with at most one effect
of the candidate list at a random magnitude, and two 20 s runs of the lab's kind of profile (random
speed steps 50-400 rpm held 3-5 s): one for fitting, one held out. All cases and both runs are one
batch of the vectorised simulator. Magnitude ranges are chosen so the effect is material (its
residual clearly above the model's floor); `DETECTION` in the benchmark output shows how the verdict
depends on the magnitude.
"""

from __future__ import annotations

import time
from dataclasses import fields, replace

import numpy as np

from bldc_core.params import SimParams
from bldc_sim.effects import Effects
from bldc_sim.profiles import random_steps
from bldc_sim.simulate import simulate

from .effects_fit import CANDIDATES

CLASSES = CANDIDATES + ("none",)
DURATION_S = 20.0
#: the lab drive's speed loop saturates near 1.2 A (the real recordings' current plateaus on speed
#: steps), far below the simulator's default 4.8 A; the cases use the lab's value, so a speed step
#: holds the current for ~0.1 s as on the rig
LAB_I_MAX_A = 1.2


def sample_effect(cls: str, rng: np.random.Generator) -> dict:
    """One effect at a random, material magnitude, as Effects fields."""
    sgn = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    if cls == "none":
        return {}
    if cls == "parameter_mismatch":
        which = rng.choice(["rs_scale", "ls_scale", "psi_scale", "j_scale"], size=2, replace=False)
        return {w: 1.0 + sgn() * rng.uniform(0.15, 0.4) for w in which}
    if cls == "dead_time":
        return {"dead_time_v": rng.uniform(0.1, 0.5)}
    if cls == "coulomb_friction":
        return {"coulomb_nm": rng.uniform(0.005, 0.03)}
    if cls == "viscous_friction":
        return {"viscous_nms": rng.uniform(1e-4, 5e-4)}
    if cls == "cogging":
        return {"cogging_nm": rng.uniform(0.01, 0.04), "cogging_phase_rad": rng.uniform(0, 2 * np.pi)}
    if cls == "current_offset":
        a, ph = rng.uniform(0.02, 0.06), rng.uniform(0, 2 * np.pi)
        return {"current_offset_alpha_a": a * np.cos(ph), "current_offset_beta_a": a * np.sin(ph)}
    if cls == "current_gain":
        d, c = sgn() * rng.uniform(0.06, 0.2), rng.uniform(-0.02, 0.02)
        return {"current_gain_alpha": 1 + c + d / 2, "current_gain_beta": 1 + c - d / 2}
    if cls == "input_delay":
        return {"input_delay_s": float(rng.integers(1, 6)) * 1e-4}
    if cls == "angle_offset":
        return {"angle_offset_rad": sgn() * rng.uniform(0.03, 0.15)}
    raise KeyError(cls)


def make_cases(n_per_class: int = 4, seed: int = 0, classes=CLASSES, duration_s: float = DURATION_S,
               nuisance: float = 0.03, i_max_a: float = LAB_I_MAX_A) -> list[dict]:
    """Simulate the case set: list of {id, cls, effect (true fields), nuisance, fit, holdout}."""
    rng = np.random.default_rng(seed)
    cases = []
    for rep in range(n_per_class):
        for cls in classes:
            cases.append({"id": len(cases), "cls": cls, "effect": sample_effect(cls, rng)})
    n = len(cases)
    nom = SimParams()
    fac = {k: rng.uniform(1 - nuisance, 1 + nuisance, n) for k in ("rs", "ls", "psi", "jm", "jd")}
    noise_i = rng.uniform(0.0005, 0.002, n)
    noise_v = rng.uniform(0.001, 0.003, n)
    # motors 0..n-1: fitting runs, n..2n-1: holdout runs of the same motors
    f2 = {k: np.tile(v, 2) for k, v in fac.items()}
    p2 = SimParams(motor=replace(nom.motor, rs_ohm=nom.motor.rs_ohm * f2["rs"], ls_h=nom.motor.ls_h * f2["ls"],
                                 psi_wb=nom.motor.psi_wb * f2["psi"], jm_kgm2=nom.motor.jm_kgm2 * f2["jm"]),
                   load=replace(nom.load, jd_kgm2=nom.load.jd_kgm2 * f2["jd"]),
                   speed_pi=replace(nom.speed_pi, i_max_a=i_max_a))
    eff_kw = {}
    d = Effects()
    for f in fields(Effects):
        vals = np.array([c["effect"].get(f.name, getattr(d, f.name)) for c in cases], float)
        eff_kw[f.name] = np.tile(vals, 2)
    eff_kw["current_noise_a"] = np.tile(noise_i, 2)
    eff_kw["voltage_noise_v"] = np.tile(noise_v, 2)
    eff = Effects(**eff_kw)
    ref = random_steps(2 * n, rng, duration_s)
    t0 = time.time()
    res = simulate(p2, ref, eff, seed=int(rng.integers(1 << 31)))
    sim_s = time.time() - t0
    for k, c in enumerate(cases):
        c["nuisance"] = {key: float(v[k]) for key, v in fac.items()}
        c["fit"] = res.recording(k, name=f"case{k:03d}_fit")
        c["holdout"] = res.recording(n + k, name=f"case{k:03d}_holdout")
    if cases:
        cases[0]["sim_wall_s"] = sim_s
    return cases


def _channel_shrink(entry, key="current_a"):
    try:
        b, a = entry["gap_before"]["holdout"][key], entry["gap_after"]["holdout"][key]
    except (KeyError, TypeError):
        return float("nan")
    if a is None or b is None:
        return float("nan")
    return float(1.0 - a / b) if b > 0 else float("nan")


def _param_error(cls, true: dict, fitted: dict) -> float | None:
    """Relative error of the effect's main physical parameter (None where it has no single one)."""
    key = {"dead_time": "dead_time_v", "coulomb_friction": "coulomb_nm", "viscous_friction": "viscous_nms",
           "cogging": "cogging_nm", "input_delay": "input_delay_s", "angle_offset": "angle_offset_rad"}.get(cls)
    if cls == "current_offset":
        t = complex(true["current_offset_alpha_a"], true["current_offset_beta_a"])
        f = complex(fitted.get("current_offset_alpha_a", 0.0), fitted.get("current_offset_beta_a", 0.0))
        return abs(f - t) / abs(t)
    if cls == "current_gain":
        t = true["current_gain_alpha"] / true["current_gain_beta"] - 1
        f = fitted.get("current_gain_alpha", 1.0) / fitted.get("current_gain_beta", 1.0) - 1
        return abs(f - t) / abs(t)
    if key is None or key not in true:
        return None
    return abs(fitted.get(key, 0.0) - true[key]) / abs(true[key])


def where_summary(result: dict) -> dict:
    """Where the unexplained residual lies: the channel with the most structure, its regions that carry
    the most excess share (energy share minus sample share) and its dominant frequency component."""
    st = result.get("structured_residual", {})
    ch = max(st, key=st.get) if st else "current"
    regs = [w for w in result["where"] if w["channel"] == ch and w["kind"] not in ("frequency", "time")]
    regs.sort(key=lambda w: -(w["share"] - w.get("sample_share", 0)))
    freq = [w for w in result["where"] if w["channel"] == ch and w["kind"] == "frequency"]
    top_f = max(freq, key=lambda w: w["share"]) if freq else None
    return {"channel": ch, "structured_share": st.get(ch),
            "regions": [f"{w['kind']}={w['region']} ({w['share']:.0%} of energy, {w['sample_share']:.0%} of samples)"
                        for w in regs[:2]],
            "frequency": f"{top_f['region']} ({top_f['share']:.0%})" if top_f else None}


def run_benchmark(n_per_class: int = 4, seed: int = 0, log=None) -> dict:
    """Simulate, diagnose blind (with the true effect among the candidates and without), score."""
    from .diagnose import decide, run_diagnosis

    t0 = time.time()
    cases = make_cases(n_per_class, seed)
    sim_s = time.time() - t0
    rows, diag_times, loop_times = [], [], []
    for c in cases:
        r = run_diagnosis([c["fit"]], [c["holdout"]])
        diag_times.append(r["wall_s"])
        loop_times.append(r.get("closed_loop", {}).get("wall_s", 0.0))
        names = [e["name"] for e in r["effects"]]
        row = {"id": c["id"], "true": c["cls"], "verdict": r["verdict"], "confidence": r["confidence"],
               "top2": names[:2], "true_effect": {k: float(v) for k, v in c["effect"].items()}}
        ent = next((e for e in r["effects"] if e["name"] == c["cls"]), None)
        if ent is not None and c["cls"] != "none":
            row["fitted"] = ent.get("params", {})
            row["shrink_holdout"] = ent.get("shrink_holdout")
            row["shrink_current_holdout"] = _channel_shrink(ent, "current_a")
            row["shrink_current_all_holdout"] = _channel_shrink(ent, "current_all_a")
            row["shrink_speed_holdout"] = _channel_shrink(ent, "speed_rpm")
            # the whole plant model's current residual: voltage replay (electrical) + closed-loop
            # replay of the reference through the simulated speed controller (mechanical)
            row["shrink_current_model_holdout"] = _channel_shrink(ent, "current_model_a")
            row["shrink_iq_loop_holdout"] = _channel_shrink(ent, "iq_loop_a")
            row["shrink_iq_locked_holdout"] = _channel_shrink(ent, "iq_locked_a")
            if c["cls"] != "parameter_mismatch":
                err = _param_error(c["cls"], c["effect"], ent.get("params", {}))
                row["param_rel_error"] = None if err is None else round(float(err), 4)
        if c["cls"] != "none":
            internal = r["_internal"]
            cands = [x for x in CANDIDATES if x != c["cls"]]
            d2 = decide(internal["entries"], internal["pm"], cands, internal["g_base"], internal["structure"])
            row["removed"] = {"verdict": d2["verdict"], "confidence": d2["confidence"],
                              "best_partial": d2["best_partial"], "where": where_summary(r)}
        rows.append(row)
        if log:
            log(f"case {c['id']:3d} {c['cls']:18s} -> {r['verdict']:18s} ({r['wall_s']:.1f} s)"
                + (f"; without it: {row['removed']['verdict']}" if "removed" in row else ""))
    out = summarise(rows, sim_s, diag_times, time.time() - t0, n_per_class, seed)
    out["timing"]["closed_loop_replay_median_s"] = round(float(np.median(loop_times)), 3)
    return out


def summarise(rows, sim_s, diag_times, wall_s, n_per_class, seed) -> dict:
    classes = list(CLASSES)
    conf = {t: {p: 0 for p in classes} for t in classes}
    for r in rows:
        conf[r["true"]][r["verdict"]] += 1
    n = len(rows)
    top1 = sum(r["verdict"] == r["true"] for r in rows) / n
    top2 = sum(r["true"] in r["top2"] for r in rows) / n
    correct = [r for r in rows if r["verdict"] == r["true"] and r["true"] != "none"]

    def med(key, subset):
        v = [r[key] for r in subset if r.get(key) is not None and np.isfinite(r[key])]
        return round(float(np.median(v)), 4) if v else None
    from .effects_fit import ELECTRICAL, MECHANICAL
    el = [r for r in correct if r["true"] in ELECTRICAL]
    me = [r for r in correct if r["true"] in MECHANICAL]
    removed = [r for r in rows if "removed" in r]
    wrong_conf = [r for r in removed if r["removed"]["verdict"] not in ("none",)]
    per_class = {}
    for cls in classes:
        rs = [r for r in rows if r["true"] == cls]
        per_class[cls] = {"n": len(rs), "top1": round(sum(r["verdict"] == cls for r in rs) / max(1, len(rs)), 3),
                          "median_shrink_holdout": med("shrink_holdout", [r for r in rs if r["verdict"] == cls]),
                          "median_shrink_current_model_holdout": med("shrink_current_model_holdout",
                                                                     [r for r in rs if r["verdict"] == cls]),
                          "median_shrink_current_voltage_replay_holdout": med("shrink_current_holdout",
                                                                              [r for r in rs if r["verdict"] == cls]),
                          "median_shrink_iq_loop_holdout": med("shrink_iq_loop_holdout", [r for r in rs if r["verdict"] == cls]),
                          "median_param_rel_error": med("param_rel_error", rs)}
    out = {
        "bench": "diagnose",
        "cases": n, "classes": classes, "n_per_class": n_per_class, "seed": seed,
        "top1_accuracy": round(top1, 4), "top2_accuracy": round(top2, 4),
        "confusion": conf,
        "correct_verdicts": len(correct),
        "median_shrink_holdout_primary_channel": med("shrink_holdout", correct),
        # the bar's figure: the current residual of the whole plant model (voltage replay + closed loop)
        "median_shrink_current_model_holdout": med("shrink_current_model_holdout", correct),
        "median_shrink_current_model_holdout_electrical_effects": med("shrink_current_model_holdout", el),
        "median_shrink_current_model_holdout_mechanical_effects": med("shrink_current_model_holdout", me),
        "median_shrink_iq_loop_holdout_mechanical_effects": med("shrink_iq_loop_holdout", me),
        "median_shrink_iq_locked_holdout_mechanical_effects": med("shrink_iq_locked_holdout", me),
        # the voltage-replay current residual alone (mechanical effects do not act on it)
        "median_shrink_current_voltage_replay_holdout": med("shrink_current_holdout", correct),
        "median_shrink_current_voltage_replay_holdout_electrical_effects": med("shrink_current_holdout", el),
        "median_shrink_current_all_samples_holdout": med("shrink_current_all_holdout", correct),
        "median_shrink_speed_holdout_mechanical_effects": med("shrink_speed_holdout", me),
        "per_class": per_class,
        "true_effect_removed": {
            "cases": len(removed),
            "confident_wrong_claims": len(wrong_conf),
            "confident_wrong_rate": round(len(wrong_conf) / max(1, len(removed)), 4),
            "unexplained_rate": round(sum(r["removed"]["confidence"] == "unexplained" for r in removed) / max(1, len(removed)), 4),
            "verdicts": {v: sum(r["removed"]["verdict"] == v for r in removed) for v in classes},
            "wrong_claims": [{"true": r["true"], "claimed": r["removed"]["verdict"]} for r in wrong_conf],
        },
        "timing": {"simulate_s": round(sim_s, 2), "diagnose_median_s": round(float(np.median(diag_times)), 3),
                   "diagnose_max_s": round(float(np.max(diag_times)), 3), "wall_s": round(wall_s, 2)},
        "rows": rows,
    }
    out["bars"] = {"top1_ge_0.85": top1 >= 0.85,
                   "median_current_model_shrink_holdout_ge_0.70": (out["median_shrink_current_model_holdout"] or 0) >= 0.70,
                   # reported, not the bar: the voltage replay alone
                   "median_current_voltage_replay_shrink_holdout_ge_0.70":
                       (out["median_shrink_current_voltage_replay_holdout"] or 0) >= 0.70,
                   "median_primary_shrink_holdout_ge_0.70": (out["median_shrink_holdout_primary_channel"] or 0) >= 0.70,
                   "diagnosis_le_60s": float(np.max(diag_times)) <= 60.0}
    return out
