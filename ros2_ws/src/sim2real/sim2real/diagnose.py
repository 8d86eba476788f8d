"""The diagnosis: calibrate, fit every candidate effect, check it on held-out recordings, decide.

Procedure (docs/diagnosis.md has the reasoning and the JSON contract):

1. Calibration (the paper's): Rs, Ls, psi from the voltage equation, J from the torque balance, on the
   fitting recordings; on each held-out recording the same calibration is redone (a held-out run may
   have another load disk), so every model gets the same freedom there.
2. Each candidate effect is fitted jointly with the calibration on the fitting recordings; on the
   held-out recordings its parameters are frozen and only the calibration is redone. An effect is
   *supported* when its sign is physical, it pays for its parameters on the fitting recordings
   (Delta BIC > BIC_MIN) and it still explains residual on the held-out ones with frozen parameters
   (deviance gain > HOLDOUT_MIN and a shrink of its channel's gap > SHRINK_MIN).
3. Confidence: a flexible generic basis per channel (speed and current polynomials, sign of the
   current, low harmonics of the electrical angle) measures how much structured residual there is to
   explain on the held-out recordings. The verdict is the supported effect with the largest held-out
   shrink if it explains at least EXPLAINED_MIN of that structured residual; a supported effect that
   explains less is a partial explanation, and the verdict is then `none` ("unexplained", with the
   best partial named and the residual localised).
4. parameter_mismatch (the calibration itself) is the verdict when no other effect is, and the
   calibrated parameters - taken from the generic-basis fit, so an unmodelled effect cannot pose as a
   parameter - differ from nominal beyond PARAM_TOL on the fitting and on the held-out recordings.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .effects_fit import CANDIDATES, CHANNEL, GENERIC_EL, GENERIC_ME, N_PARAMS, NOMINAL, WINDOW, Model, Problem, gap_of
from .signals import prepare

BIC_MIN = 5.0
HOLDOUT_MIN = 10.0
SHRINK_MIN = 0.03
EXPLAINED_MIN = 0.82
#: the calibration alone is the verdict only when the generic basis finds less structure than this
#: (share of the channel's gap) after it
STRUCTURE_MAX = 0.3
#: relative deviation from nominal beyond which the calibration itself is the finding
PARAM_TOL = {"rs_ohm": 0.12, "ls_h": 0.3, "psi_wb": 0.08, "j_kgm2": 0.12}
#: the gaps are floored at these before ratios are taken (a noise-free simulator has zero gaps)
GAP_FLOOR = {"current": 2e-3, "speed": 0.02, "current_model": 2e-3, "iq_loop": 2e-3}
NOISE_GAIN_MIN = 0.2   # the noise-reaction nuisance goes on when it removes this share of the baseline loss


def _signals(recs):
    return [r if hasattr(r, "we") else prepare(r) for r in recs]


def _ch_key(ch):
    return {"current": "current_a", "speed": "speed_rpm", "current_model": "current_model_a", "iq_loop": "iq_loop_a"}[ch]


def _shrink(g0, g1, ch):
    f = GAP_FLOOR[ch]
    if g0.get(_ch_key(ch)) is None or g1.get(_ch_key(ch)) is None:
        return None
    a, b = max(g0[_ch_key(ch)], f), max(g1[_ch_key(ch)], f)
    return 1.0 - b / a


def _loss(m: Model, ch):
    return m.loss_el if ch == "current" else m.loss_me / WINDOW  # windows overlap N-fold


def _n(p: Problem, ch):
    if ch == "current":
        return max(1, int(sum(s.valid.sum() for s in p.sigs)))
    return max(1, int(sum(len(w.k) for w in p.mw) / WINDOW))


def choose_noise(sigs) -> dict:
    """Does the drive's current loop react to measurement noise (lab drive: yes; simulator: no)?"""
    p0, p1 = Problem(sigs, noise=False), Problem(sigs, noise=True)
    m0, m1 = p0.fit(()), p1.fit(())
    r0, r1 = p0.residuals(m0), p1.residuals(m1)
    gain = 1.0 - r1.rss_el / max(r0.rss_el, 1e-30)
    on = bool(gain >= NOISE_GAIN_MIN and m1.noise_k[0] < 0)
    return {"on": on, "rss_share_removed": float(gain), "k_d_v_per_a": m1.noise_k[0], "k_q_v_per_a": m1.noise_k[1]}


def _gap_brief(g):
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in g.items()}


def run_diagnosis(fit_recs, holdout_recs=(), candidates=CANDIDATES, noise: str | bool = "auto",
                  closed_loop: bool = True) -> dict:
    """Diagnose; returns the JSON-able result plus '_internal' (problems and models, for the report).
    closed_loop: replay the recorded reference through the simulated speed controller for every model
    (closed_loop.py) and report `iq_loop_a` / `current_model_a` in the gap dicts (None when off)."""
    t0 = time.time()
    reg = []  # (gap dict, problem, model): filled with the closed-loop residual once all models are fitted

    def B(g, p, m):
        b = _gap_brief(g)
        reg.append((b, p, m))
        return b
    fit_s = _signals(fit_recs)
    ho_s = _signals(holdout_recs)
    if not fit_s:
        raise ValueError("diagnose needs at least one fitting recording")
    noise_info = choose_noise(fit_s) if noise == "auto" else {"on": bool(noise)}
    pf = Problem(fit_s, noise=noise_info["on"])
    pf.set_scales()
    ph = Problem(ho_s, noise=noise_info["on"]) if ho_s else None
    if ph is not None:
        ph.set_scales()
    # --- calibration, nominal, generic
    base = pf.fit(())
    nominal = pf.nominal()
    g_base, g_nom = gap_of(pf.residuals(base)), gap_of(pf.residuals(nominal))
    gen_el, gen_me = pf.fit((GENERIC_EL,)), pf.fit((GENERIC_ME,))
    g_gen = {"current": gap_of(pf.residuals(gen_el)), "speed": gap_of(pf.residuals(gen_me))}
    if ph is not None:
        base_h = ph.fit(())
        nominal_h = ph.nominal()
        g_base_h, g_nom_h = gap_of(ph.residuals(base_h)), gap_of(ph.residuals(nominal_h))
        gen_el_h = ph.fit((GENERIC_EL,), frozen=gen_el)
        gen_me_h = ph.fit((GENERIC_ME,), frozen=gen_me)
        gen_h = {"current": gen_el_h, "speed": gen_me_h}
    # --- candidates
    models, entries = {}, []
    cands = [c for c in CANDIDATES if c != "parameter_mismatch"]
    for e in cands:
        ch = CHANNEL[e]
        m = pf.fit((e,))
        models[e] = m
        g1 = gap_of(pf.residuals(m))
        d_fit = 2.0 * (_loss(base, ch) - _loss(m, ch))
        bic = d_fit - N_PARAMS[e] * math.log(_n(pf, ch))
        ent = {"name": e, "channel": ch, "params": m.physical().get(e, {}),
               "gap_before": {"fit": B(g_base, pf, base)}, "gap_after": {"fit": B(g1, pf, m)},
               "shrink_fit": round(_shrink(g_base, g1, ch), 4), "delta_bic_fit": round(bic, 1),
               "plausible": m.plausible(e)}
        if ph is not None:
            mh = ph.fit((e,), frozen=m)
            models[e + "@holdout"] = mh
            gh = gap_of(ph.residuals(mh))
            d_ho = 2.0 * (_loss(base_h, ch) - _loss(mh, ch))
            d_gen = 2.0 * (_loss(base_h, ch) - _loss(gen_h[ch], ch))
            ent["gap_before"]["holdout"] = B(g_base_h, ph, base_h)
            ent["gap_after"]["holdout"] = B(gh, ph, mh)
            ent["shrink_holdout"] = round(_shrink(g_base_h, gh, ch), 4)
            ent["deviance_gain_holdout"] = round(d_ho, 1)
            sg = _shrink(g_base_h, gap_of(ph.residuals(gen_h[ch])), ch)
            ent["explained_share"] = round(float(ent["shrink_holdout"] / sg) if sg > SHRINK_MIN else
                                           (1.0 if ent["shrink_holdout"] > SHRINK_MIN else 0.0), 3)
            ent["supported"] = bool(ent["plausible"] and bic > BIC_MIN and d_ho > HOLDOUT_MIN
                                    and ent["shrink_holdout"] > SHRINK_MIN)
        else:
            d_gen = 2.0 * (_loss(base, ch) - _loss(gen_el if ch == "current" else gen_me, ch))
            d_gen -= len((gen_el if ch == "current" else gen_me).coef.get(GENERIC_EL if ch == "current" else GENERIC_ME, [])) \
                * math.log(_n(pf, ch))
            sg = _shrink(g_base, g_gen[ch], ch)
            ent["explained_share"] = round(float(ent["shrink_fit"] / sg) if sg > SHRINK_MIN else
                                           (1.0 if ent["shrink_fit"] > SHRINK_MIN else 0.0), 3)
            ent["supported"] = bool(ent["plausible"] and bic > 2 * BIC_MIN and ent["shrink_fit"] > SHRINK_MIN)
        ent["shrink"] = ent.get("shrink_holdout", ent["shrink_fit"])
        ent["confident"] = bool(ent["supported"] and ent["explained_share"] >= EXPLAINED_MIN)
        entries.append(ent)
    # --- parameter mismatch: the calibration, judged on the generic fits' parameters
    pm = None
    if True:
        def scales(gel, gme):
            return {"rs_ohm": gel.rs / NOMINAL.motor.rs_ohm, "ls_h": gel.ls / NOMINAL.motor.ls_h,
                    "psi_wb": gel.psi / NOMINAL.motor.psi_wb, "j_kgm2": float(np.median(gme.j)) / NOMINAL.j_total_kgm2}
        sc_fit = scales(gen_el, gen_me)
        dev_fit = {k: v - 1.0 for k, v in sc_fit.items()}
        out = {k: abs(v) > PARAM_TOL[k] for k, v in dev_fit.items()}
        pm = {"name": "parameter_mismatch", "channel": "both",
              "params": {"rs_scale": sc_fit["rs_ohm"], "ls_scale": sc_fit["ls_h"], "psi_scale": sc_fit["psi_wb"],
                         "j_scale": sc_fit["j_kgm2"]},
              "calibrated": base.base(),
              "gap_before": {"fit": B(g_nom, pf, nominal)}, "gap_after": {"fit": B(g_base, pf, base)},
              "shrink_fit": round(_shrink(g_nom, g_base, "current"), 4), "plausible": True}
        if ph is not None:
            sc_h = scales(gen_el_h, gen_me_h)
            dev_h = {k: v - 1.0 for k, v in sc_h.items()}
            both = [k for k in out if out[k] and abs(dev_h[k]) > PARAM_TOL[k] and np.sign(dev_h[k]) == np.sign(dev_fit[k])]
            pm["params_holdout"] = {"rs_scale": sc_h["rs_ohm"], "ls_scale": sc_h["ls_h"], "psi_scale": sc_h["psi_wb"],
                                    "j_scale": sc_h["j_kgm2"]}
            pm["gap_before"]["holdout"] = B(g_nom_h, ph, nominal_h)
            pm["gap_after"]["holdout"] = B(g_base_h, ph, base_h)
            pm["shrink_holdout"] = round(_shrink(g_nom_h, g_base_h, "current"), 4)
        else:
            both = [k for k in out if out[k]]
        pm["beyond_tolerance"] = both
        pm["supported"] = bool(both)
        pm["shrink"] = pm.get("shrink_holdout", pm["shrink_fit"])
        pm["confident"] = pm["supported"]
        for k in ("params", "params_holdout"):
            if k in pm:
                pm[k] = {a: round(float(b), 4) for a, b in pm[k].items()}
    # --- verdict and ordering
    if ph is not None:
        structure = {ch: round(_shrink(g_base_h, gap_of(ph.residuals(gen_h[ch])), ch), 4) for ch in ("current", "speed")}
    else:
        structure = {ch: round(_shrink(g_base, g_gen[ch], ch), 4) for ch in ("current", "speed")}
    dec = decide(entries, pm, candidates, g_base, structure)
    # --- how far: the verdict and the top few supported effects combined
    gap = {"fit": {"nominal": B(g_nom, pf, nominal), "calibrated": B(g_base, pf, base)}}
    if ph is not None:
        gap["holdout"] = {"nominal": B(g_nom_h, ph, nominal_h), "calibrated": B(g_base_h, ph, base_h)}
    supported = [e["name"] for e in dec["effects"] if e.get("supported") and e["name"] not in ("none", "parameter_mismatch")]
    combos = {}
    if dec["verdict"] not in ("none", "parameter_mismatch"):
        combos["verdict"] = (dec["verdict"],)
    for k in (2, 3):
        if len(supported) >= k:
            combos[f"top{k}"] = tuple(supported[:k])
    combo_models = {}
    for label, effs in combos.items():
        mc = models[effs[0]] if len(effs) == 1 else pf.fit(effs)
        gap["fit"][label] = B(gap_of(pf.residuals(mc)), pf, mc)
        gap["fit"][label]["effects"] = list(effs)
        combo_models[label] = mc
        if ph is not None:
            mch = ph.fit(effs, frozen=mc)
            combo_models[label + "@holdout"] = mch
            gap["holdout"][label] = B(gap_of(ph.residuals(mch)), ph, mch)
            gap["holdout"][label]["effects"] = list(effs)
    # per held-out recording (the real-data bar is per file)
    per_file = []
    if ph is not None and "verdict" in combo_models:
        mv = combo_models["verdict"]
        for r, s in enumerate(ho_s):
            p1 = Problem([s], noise=noise_info["on"])
            p1.set_scales()
            b1 = p1.fit(())
            v1 = p1.fit(combos["verdict"], frozen=mv)
            g0, g1 = gap_of(p1.residuals(b1)), gap_of(p1.residuals(v1))
            ch = CHANNEL[dec["verdict"]]
            per_file.append({"recording": s.name, "channel": ch, "calibrated": round(g0[_ch_key(ch)], 6),
                             "verdict": round(g1[_ch_key(ch)], 6), "shrink": round(_shrink(g0, g1, ch), 4),
                             "current_model": {"calibrated": B(g0, p1, b1), "verdict": B(g1, p1, v1)}})
        gap["holdout_per_recording"] = per_file
    # --- closed-loop replay of every model reported, one simulator batch; fill the gap dicts
    t_loop = time.time()
    loop_error = None
    if closed_loop:
        from .closed_loop import attach

        try:
            attach([(p, m) for _, p, m in reg])
        except ValueError as exc:   # the simulator refused a model's data: report, keep the diagnosis
            loop_error = str(exc).splitlines()[0]
            for _, p, _ in reg:
                p.loop_cache.clear()
        for b, p, m in reg:
            g = gap_of(p.residuals(m))
            b.update({k: (round(g[k], 6) if g[k] is not None else None) for k in ("iq_loop_a", "current_model_a")})
    t_loop = time.time() - t_loop
    for f in per_file:
        cm = f["current_model"]
        cm["shrink"] = _r4(_shrink(cm["calibrated"], cm["verdict"], "current_model"))
        for k in ("calibrated", "verdict"):
            cm[k] = {key: cm[k][key] for key in ("current_a", "iq_loop_a", "iq_locked_a", "current_model_a")}
    for part in (gap.get("fit"), gap.get("holdout")):
        if part and "verdict" in part:
            ch = CHANNEL[dec["verdict"]]
            part["verdict_shrink_vs_calibrated"] = {
                k: _r4(_shrink(part["calibrated"], part["verdict"], k)) for k in ("current", "speed", "current_model", "iq_loop")}
            part["verdict_shrink_vs_calibrated"]["channel"] = ch
    # --- where (on the held-out recordings when there are any: the diagnosis' claim is checked there)
    from .localise import where as where_of

    loc_p, loc_m = (ph, base_h) if ph is not None else (pf, base)
    where = where_of(loc_p, loc_p.residuals(loc_m))
    where_after = None
    if "verdict" in combo_models:
        mv = combo_models["verdict@holdout"] if ph is not None else combo_models["verdict"]
        where_after = where_of(loc_p, loc_p.residuals(mv))
    result = {
        "verdict": dec["verdict"],
        "confidence": dec["confidence"],
        "structured_residual": structure,
        "best_partial": dec["best_partial"],
        "effects": dec["effects"],
        "where": where,
        "where_after_verdict": where_after,
        "gap": gap,
        "calibration": {"fit": base.base(), "nominal": {"rs_ohm": NOMINAL.motor.rs_ohm, "ls_h": NOMINAL.motor.ls_h,
                                                        "psi_wb": NOMINAL.motor.psi_wb, "j_kgm2": NOMINAL.j_total_kgm2},
                        "holdout": base_h.base() if ph is not None else None},
        "noise_reaction": noise_info,
        "candidates": list(candidates),
        "recordings": {"fit": [s.name for s in fit_s], "holdout": [s.name for s in ho_s]},
        "closed_loop": dict(_loop_info(fit_s, ho_s, closed_loop, t_loop), error=loop_error),
        "wall_s": round(time.time() - t0, 3),
    }
    result["_internal"] = {"combo_models": combo_models, "entries": entries, "pm": pm, "g_base": g_base, "structure": structure, "pf": pf, "ph": ph, "base": base, "nominal": nominal, "models": models,
                           "base_h": base_h if ph is not None else None,
                           "gen": {"current": gen_el, "speed": gen_me}}
    return result


def _r4(x):
    return None if x is None else round(float(x), 4)


def _loop_info(fit_s, ho_s, on, wall):
    """The speed-loop setup the closed-loop replay identified on each recording."""
    out = {"on": bool(on), "wall_s": round(wall, 3), "recordings": []}
    if on:
        for s in list(fit_s) + list(ho_s):
            ls = s.meta.get("loop")
            out["recordings"].append({"recording": s.name, **({k: round(float(v), 6) for k, v in ls.items() if np.ndim(v) == 0}
                                                             if ls else {"replayed": False})})
    return out


def decide(entries, pm, candidates, g_base, structure) -> dict:
    """Verdict among `candidates` from the fitted entries (the withheld benchmark calls it twice: with
    the true effect in the list and without)."""
    entries = [e for e in entries if e["name"] in candidates]
    pm = pm if "parameter_mismatch" in candidates else None
    conf = sorted([e for e in entries if e["confident"]], key=lambda e: -e["shrink"])
    partial = sorted([e for e in entries if e["supported"] and not e["confident"]], key=lambda e: -e["shrink"])
    rest = sorted([e for e in entries if not e["supported"]], key=lambda e: -e["shrink"])
    if conf:
        verdict, confidence = conf[0]["name"], "high"
    elif pm is not None and pm["supported"] and not partial and max(structure.values()) <= STRUCTURE_MAX:
        verdict, confidence = "parameter_mismatch", "high"
    elif partial or max(structure.values()) > STRUCTURE_MAX:
        verdict, confidence = "none", "unexplained"
    else:
        verdict, confidence = "none", "no structured residual"
    base_gap = pm["gap_after"] if pm else {"fit": _gap_brief(g_base)}
    none_entry = {"name": "none", "channel": "both", "params": {}, "gap_before": base_gap, "gap_after": base_gap,
                  "shrink": 0.0, "supported": verdict == "none", "confident": verdict == "none"}
    pm_sup = [pm] if pm is not None and pm["supported"] else []
    pm_not = [pm] if pm is not None and not pm["supported"] else []
    ordered = conf + pm_sup + partial + [none_entry] + pm_not + rest
    return {"verdict": verdict, "confidence": confidence,
            "best_partial": partial[0]["name"] if (verdict == "none" and partial) else None,
            "effects": [dict(e) for e in ordered]}


def to_json(result: dict) -> dict:
    """The result without internals, numpy scalars as plain numbers."""
    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items() if not str(k).startswith("_")}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (np.floating, float)):
            v = float(x)
            return v if math.isfinite(v) else None
        if isinstance(x, (np.integer,)):
            return int(x)
        if isinstance(x, np.bool_):
            return bool(x)
        return x
    return clean(result)
