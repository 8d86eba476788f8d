"""Figures of a diagnosis (PNG, matplotlib Agg) and a short index.md beside them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bldc_core.units import RPM_PER_RAD_S


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_report(result: dict, out_dir) -> list[str]:
    plt = _plt()
    from .localise import maps, spectrum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    it = result["_internal"]
    p, base = (it["ph"], it["base_h"]) if it["ph"] is not None else (it["pf"], it["base"])
    where_set = "held-out" if it["ph"] is not None else "fitting"
    mv = it["combo_models"].get("verdict@holdout" if it["ph"] is not None else "verdict")
    res0 = p.residuals(base)
    res1 = p.residuals(mv) if mv is not None else None
    files = []

    # 1. residual time series per recording (current |e_i| and speed), before/after the verdict
    n = len(p.sigs)
    fig, axs = plt.subplots(2 * n, 1, figsize=(12, 3.0 * 2 * n), squeeze=False)
    for r, s in enumerate(p.sigs):
        w_rpm = s.we / s.pole_pairs * RPM_PER_RAD_S
        ax = axs[2 * r, 0]
        e0 = np.where(s.settled, np.abs(res0.e_i[r]), np.nan)
        ax.plot(s.t, e0, lw=0.6, label="calibrated")
        if res1 is not None:
            ax.plot(s.t, np.where(s.settled, np.abs(res1.e_i[r]), np.nan), lw=0.6, label=f"+ {result['verdict']}")
        ax.set_ylabel("|current residual| (A)")
        ax.set_title(f"{s.name}: equivalent current residual (settled samples)")
        ax2 = ax.twinx()
        ax2.plot(s.t, w_rpm, color="0.6", lw=0.6)
        ax2.set_ylabel("speed (rpm)", color="0.5")
        ax.legend(loc="upper left", fontsize=8)
        ax = axs[2 * r + 1, 0]
        mw = p.mw[r]
        tk = s.t[np.minimum(mw.k + 5, len(s) - 1)]
        ax.plot(tk, np.where(mw.settled, res0.e_w[r], np.nan), lw=0.6, label="calibrated")
        if res1 is not None:
            ax.plot(tk, np.where(mw.settled, res1.e_w[r], np.nan), lw=0.6, label=f"+ {result['verdict']}")
        ax.set_ylabel("speed residual (rpm / 0.1 s)")
        ax.set_xlabel("t (s)")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    f = out / "residual_time.png"
    fig.savefig(f, dpi=80)
    plt.close(fig)
    files.append(f.name)

    # 2. residual maps: RMS by speed band x current band
    grids, _, _ = maps(p, res0)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4))
    for ax, ch, unit in ((axs[0], "current", "A"), (axs[1], "speed", "rpm")):
        g = grids[ch]
        im = ax.imshow(g["rms"], origin="lower", aspect="auto", cmap="viridis")
        sb, cb = g["speed_bands"], g["current_bands"]
        ax.set_xticks(range(len(sb) - 1), [f"{a:g}-{b:g}" if b < 1e8 else f">{a:g}" for a, b in zip(sb[:-1], sb[1:])])
        ax.set_yticks(range(len(cb) - 1), [f"{a:g}-{b:g}" if b < 1e8 else f">{a:g}" for a, b in zip(cb[:-1], cb[1:])])
        ax.set_xlabel("|speed| (rpm)")
        ax.set_ylabel("|iq| (A)")
        for i in range(g["rms"].shape[0]):
            for j in range(g["rms"].shape[1]):
                if g["count"][i, j]:
                    ax.text(j, i, f"{g['rms'][i, j]:.3g}\nn={int(g['count'][i, j])}", ha="center", va="center",
                            fontsize=7, color="w")
        ax.set_title(f"{ch} residual RMS ({unit}), calibrated model, {where_set} recordings")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    f = out / "residual_map.png"
    fig.savefig(f, dpi=80)
    plt.close(fig)
    files.append(f.name)

    # 3. spectra: harmonic shares before / after, and the FFT of the current residual
    sp0 = spectrum(p, res0)
    sp1 = spectrum(p, res1) if res1 is not None else None
    fig, axs = plt.subplots(1, 3, figsize=(16, 4))
    for ax, ch in ((axs[0], "current"), (axs[1], "speed")):
        keys = list(sp0.get(ch, {}))
        x = np.arange(len(keys))
        ax.bar(x - 0.2, [sp0[ch][k] for k in keys], 0.4, label="calibrated")
        if sp1 is not None and ch in sp1:
            ax.bar(x + 0.2, [sp1[ch].get(k, 0) for k in keys], 0.4, label=f"+ {result['verdict']} (own total)")
        ax.set_xticks(x, keys, rotation=60, ha="right", fontsize=7)
        ax.set_ylabel("share of residual energy")
        ax.set_title(f"{ch} residual by frequency")
        ax.legend(fontsize=7)
    ax = axs[2]
    for r, s in enumerate(p.sigs):
        e = np.where(s.settled & np.isfinite(res0.e_i[r].real), res0.e_i[r], 0)
        if len(e) < 64:
            continue
        f_hz = np.fft.fftshift(np.fft.fftfreq(len(e), s.ts))
        P = np.fft.fftshift(np.abs(np.fft.fft(e - e.mean())) ** 2) / len(e)
        k = max(1, len(P) // 400)
        ax.semilogy(f_hz[::k], np.convolve(P, np.ones(k) / k, "same")[::k], lw=0.6, label=s.name)
    ax.set_xlabel("frequency in the encoder frame (Hz; negative = turning backwards)")
    ax.set_ylabel("power (A^2)")
    ax.set_title("current residual spectrum (calibrated)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    f = out / "residual_spectrum.png"
    fig.savefig(f, dpi=80)
    plt.close(fig)
    files.append(f.name)

    # 4. effect ranking
    ents = [e for e in result["effects"] if e["name"] != "none"]
    fig, ax = plt.subplots(figsize=(10, 4))
    x = np.arange(len(ents))
    ax.bar(x - 0.2, [e.get("shrink_fit", 0) or 0 for e in ents], 0.4, label="fit recordings")
    ax.bar(x + 0.2, [e.get("shrink_holdout", e.get("shrink", 0)) or 0 for e in ents], 0.4, label="held-out (frozen)")
    ax.set_xticks(x, [e["name"] + ("*" if e.get("confident") else "") for e in ents], rotation=40, ha="right")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylim(-0.5, 1.05)
    ax.set_ylabel("shrink of the effect's channel gap")
    ax.set_title(f"candidates (* = supported and confident); verdict: {result['verdict']}")
    ax.legend()
    fig.tight_layout()
    f = out / "effects.png"
    fig.savefig(f, dpi=80)
    plt.close(fig)
    files.append(f.name)

    # index
    lines = [f"# Diagnosis: {', '.join(result['recordings']['fit'])}", "",
             f"verdict: **{result['verdict']}** ({result['confidence']})", ""]
    g = result["gap"]
    for part in ("fit", "holdout"):
        if part in g:
            lines.append(f"## gap, {part} recordings")
            lines.append("")
            lines.append("| model | current (A) | speed (rpm / 0.1 s) |")
            lines.append("|---|---|---|")
            for k, v in g[part].items():
                if isinstance(v, dict) and "current_a" in v:
                    lines.append(f"| {k} | {v['current_a']:.4g} | {v['speed_rpm']:.4g} |")
            lines.append("")
    lines += [f"![{n}]({n})" for n in files]
    (out / "index.md").write_text("\n".join(lines) + "\n")
    return files
