"""Where the gap lies: the residual's energy split by time segment, operating region and frequency.

Every split reports, per region, the share of the channel's residual energy (sum of squares over the
settled samples / windows) it carries, the share of samples it holds and its RMS; a region whose
energy share far exceeds its sample share is where the model fails.

* time: 1 s segments
* speed band (|w| rpm), current band (|iq| A), motion (accelerating / decelerating / steady, from the
  speed trend), near zero speed (|w| < 30 rpm) and reversal (a sign change within +-0.2 s)
* frequency (current channel): least-squares projection of the encoder-frame residual on
  exp(j k theta_e): k = 0 (constant in the rotor frame: parameters, dead-time's fundamental, delay,
  angle), k = -1 (constant in the stationary frame: current offsets), +-1, -2 (negative sequence:
  gain mismatch), +-6 (dead-time / cogging harmonics); a low-frequency part (< 2 Hz drift of the
  remainder) and the broadband rest. Speed channel: the 6x harmonic and 1x of the electrical angle
  at the window starts, low-frequency drift and the rest.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from bldc_core.units import RPM_PER_RAD_S

SPEED_BANDS_RPM = (0, 30, 100, 200, 300, 1e9)
CURRENT_BANDS_A = (0, 0.05, 0.2, 0.5, 1e9)
HARMONICS = (0, -1, 1, -2, 2, 6, -6)


def _band_label(lo, hi, unit):
    return f"{lo:g}-{hi:g} {unit}" if hi < 1e8 else f">{lo:g} {unit}"


def _per_sample(p, res):
    """Concatenated per-sample arrays over the recordings for the current channel and per-window for speed."""
    el = {"e": [], "w": [], "iq": [], "acc": [], "t": [], "theta": [], "rec": [], "rev": []}
    me = {"e": [], "w": [], "iq": [], "acc": [], "t": [], "theta": [], "rec": [], "rev": []}
    for r, (s, ei, ew, mw) in enumerate(zip(p.sigs, res.e_i, res.e_w, p.mw)):
        w_rpm = s.we / s.pole_pairs * RPM_PER_RAD_S
        w_s = uniform_filter1d(w_rpm, 11, mode="nearest")
        acc = np.gradient(w_s, s.t)  # rpm/s
        sign = np.sign(np.where(np.abs(w_s) < 5, 0, w_s))
        rev = np.zeros(len(s), bool)
        flips = np.flatnonzero(np.abs(np.diff(sign)) == 2)
        for f in flips:
            rev[max(0, f - 20):f + 20] = True
        m = s.settled & np.isfinite(ei.real)
        for d, src in ((el, None),):
            d["e"].append(ei[m]); d["w"].append(w_rpm[m]); d["iq"].append(s.i.imag[m]); d["acc"].append(acc[m])
            d["t"].append(s.t[m]); d["theta"].append(s.theta[m]); d["rec"].append(np.full(m.sum(), r)); d["rev"].append(rev[m])
        k = mw.k[mw.settled]
        mid = np.minimum(k + 5, len(s) - 1)
        me["e"].append(ew[mw.settled]); me["w"].append(w_rpm[mid]); me["iq"].append(s.i.imag[mid]); me["acc"].append(acc[mid])
        me["t"].append(s.t[mid]); me["theta"].append(s.theta[k]); me["rec"].append(np.full(len(k), r)); me["rev"].append(rev[mid])
    cat = lambda d: {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in d.items()}  # noqa: E731
    return cat(el), cat(me)


def _split(d, masks: dict, kind: str, channel: str, total: float):
    out = []
    n = max(1, len(d["e"]))
    for label, m in masks.items():
        if not np.any(m):
            continue
        e2 = np.abs(d["e"][m]) ** 2
        out.append({"kind": kind, "region": label, "channel": channel,
                    "share": round(float(e2.sum() / total), 4) if total > 0 else 0.0,
                    "sample_share": round(float(m.sum() / n), 4),
                    "rms": round(float(np.sqrt(e2.mean())), 6)})
    return out


def regions(d, channel: str):
    e2 = np.abs(d["e"]) ** 2
    total = float(e2.sum())
    out = []
    w, iq, acc = np.abs(d["w"]), np.abs(d["iq"]), d["acc"]
    out += _split(d, {_band_label(lo, hi, "rpm"): (w >= lo) & (w < hi)
                      for lo, hi in zip(SPEED_BANDS_RPM[:-1], SPEED_BANDS_RPM[1:])}, "speed_band", channel, total)
    out += _split(d, {_band_label(lo, hi, "A"): (iq >= lo) & (iq < hi)
                      for lo, hi in zip(CURRENT_BANDS_A[:-1], CURRENT_BANDS_A[1:])}, "current_band", channel, total)
    thr = 300.0  # rpm/s
    out += _split(d, {"accelerating": acc > thr, "decelerating": acc < -thr, "steady": np.abs(acc) <= thr},
                  "motion", channel, total)
    out += _split(d, {"near zero speed (<30 rpm)": w < 30, "reversal (+-0.2 s)": d["rev"].astype(bool)},
                  "low_speed", channel, total)
    return out


def segments(d, channel: str, seg_s: float = 1.0):
    e2 = np.abs(d["e"]) ** 2
    total = float(e2.sum())
    masks = {}
    for r in np.unique(d["rec"]).astype(int) if len(d["rec"]) else []:
        mr = d["rec"] == r
        t = d["t"]
        for s0 in np.arange(0, float(t[mr].max()) + seg_s, seg_s):
            m = mr & (t >= s0) & (t < s0 + seg_s)
            if m.any():
                masks[f"rec{r} {s0:.0f}-{s0 + seg_s:.0f} s"] = m
    return _split(d, masks, "time", channel, total)


def harmonic_shares(e, theta, t=None, harmonics=HARMONICS, lf_hz: float = 2.0, ts: float = 0.01):
    """Energy shares of the complex residual e (encoder frame) at exp(j k theta), plus low-frequency
    drift of the remainder and the broadband rest. Joint least squares over the harmonics."""
    e = np.asarray(e, complex)
    tot = float(np.sum(np.abs(e) ** 2))
    if tot <= 0 or len(e) < 20:
        return {}
    B = np.stack([np.exp(1j * k * theta) for k in harmonics], axis=1)
    c, *_ = np.linalg.lstsq(B, e, rcond=None)
    out = {}
    for k, ck in zip(harmonics, c):
        name = {0: "0x (rotor-frame constant)", -1: "-1x (stationary-frame constant)"}.get(k, f"{k:+d}x")
        out[name] = float(np.sum(np.abs(B[:, list(harmonics).index(k)] * ck) ** 2) / tot)
    rest = e - B @ c
    n_lf = max(3, int(round(1.0 / (lf_hz * ts))))
    lf = uniform_filter1d(rest.real, n_lf, mode="nearest") + 1j * uniform_filter1d(rest.imag, n_lf, mode="nearest")
    out[f"low frequency (<{lf_hz:g} Hz)"] = float(np.sum(np.abs(lf) ** 2) / tot)
    out["broadband rest"] = float(np.sum(np.abs(rest - lf) ** 2) / tot)
    return {k: round(v, 4) for k, v in out.items()}


def spectrum(p, res):
    el, me = _per_sample(p, res)
    out = {"current": harmonic_shares(el["e"], el["theta"]) if len(el["e"]) else {}}
    if len(me["e"]):
        # speed: real residual; project on cos/sin of 6x and 1x
        e = me["e"]
        th = me["theta"]
        B = np.stack([np.ones_like(e), np.cos(6 * th), np.sin(6 * th), np.cos(th), np.sin(th)], axis=1)
        c, *_ = np.linalg.lstsq(B, e, rcond=None)
        tot = float(np.sum(e ** 2)) or 1.0
        parts = {"mean": B[:, :1] @ c[:1], "6x": B[:, 1:3] @ c[1:3], "1x": B[:, 3:5] @ c[3:5]}
        rest = e - B @ c
        lf = uniform_filter1d(rest, 50, mode="nearest")
        sp = {k: round(float(np.sum(v ** 2) / tot), 4) for k, v in parts.items()}
        sp["low frequency (<2 Hz)"] = round(float(np.sum(lf ** 2) / tot), 4)
        sp["broadband rest"] = round(float(np.sum((rest - lf) ** 2) / tot), 4)
        out["speed"] = sp
    return out


def where(p, res) -> list[dict]:
    """The JSON `where` list: regions and segments of both channels, highest excess share first
    within each kind; the frequency split comes as kind 'frequency'."""
    el, me = _per_sample(p, res)
    out = []
    for d, ch in ((el, "current"), (me, "speed")):
        if len(d["e"]) == 0:
            continue
        out += regions(d, ch)
        seg = segments(d, ch)
        seg.sort(key=lambda r: -r["share"])
        out += seg[:5]
    for ch, sp in spectrum(p, res).items():
        for k, v in sp.items():
            out.append({"kind": "frequency", "region": k, "channel": ch, "share": v})
    return out


def maps(p, res):
    """RMS residual by speed band x current band (for the report's residual map)."""
    el, me = _per_sample(p, res)
    grids = {}
    for d, ch in ((el, "current"), (me, "speed")):
        sb, cb = SPEED_BANDS_RPM, CURRENT_BANDS_A
        g = np.full((len(cb) - 1, len(sb) - 1), np.nan)
        cnt = np.zeros_like(g)
        w, iq = np.abs(d["w"]), np.abs(d["iq"])
        for i, (a, b) in enumerate(zip(cb[:-1], cb[1:])):
            for j, (lo, hi) in enumerate(zip(sb[:-1], sb[1:])):
                m = (iq >= a) & (iq < b) & (w >= lo) & (w < hi)
                if m.sum() >= 3:
                    g[i, j] = np.sqrt(np.mean(np.abs(d["e"][m]) ** 2))
                    cnt[i, j] = m.sum()
        grids[ch] = {"rms": g, "count": cnt, "speed_bands": sb, "current_bands": cb}
    return grids, el, me
