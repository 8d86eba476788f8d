"""The offline score report of `bldc eval --report` / `bldc demo`: PNG figures or one HTML page.

Per file: estimates vs encoder over time, error over time (scored window shaded), and boxplots of the
error by estimator, split steady / transient. The HTML page embeds the figures (base64 PNG) and the
RMSE tables (overall and by segment); the JSON summary is `bldc eval --json` (bldc_core.evaluate).
Scoring itself lives in bldc_core.evaluate (segments, RMSE); this module only draws.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np


def _figure(fname: str, series: dict, result: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bldc_core.evaluate import segments

    window = result["window"]
    t = np.asarray(series["t"], float)
    truth = np.asarray(series["omega"], float)
    names = [n for n in series if n not in ("t", "omega") and not n.startswith("_")]
    fig = plt.figure(figsize=(12, 9), constrained_layout=True)
    gs = fig.add_gridspec(3, 2, height_ratios=[1.2, 1, 1])
    ax1 = fig.add_subplot(gs[0, :])
    ax2 = fig.add_subplot(gs[1, :], sharex=ax1)
    ax1.plot(t, truth, color="k", lw=1.5, label="encoder")
    for n in names:
        e = np.asarray(series[n], float)
        ax1.plot(t, e, lw=0.9, label=n)
        ax2.plot(t, e - truth, lw=0.8, label=n)
    tw = t[min(window, len(t)) - 1] if len(t) else 0
    for ax in (ax1, ax2):
        ax.axvspan(t[0] if len(t) else 0, tw, color="0.92", zorder=0)
        ax.grid(alpha=0.3)
    ax1.set_ylabel("speed (rpm)")
    ax1.set_title(f"{fname}: estimates vs encoder (scored window shaded, first {window} samples)")
    ax1.legend(loc="upper left", fontsize=8, ncol=min(6, len(names) + 1))
    ax2.set_ylabel("error (rpm)")
    ax2.set_xlabel("t (s)")
    seg = segments(t[:window], truth[:window], np.asarray(series["_ref"], float)[:window] if "_ref" in series else None)
    for col, part in enumerate(("steady", "transient")):
        ax = fig.add_subplot(gs[2, col])
        data, labels = [], []
        for n in names:
            e = (np.asarray(series[n], float)[:window] - truth[:window])[seg[part]]
            e = e[np.isfinite(e)]
            if e.size:
                data.append(e)
                labels.append(n)
        if data:
            ax.boxplot(data, showfliers=False)
            ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, fontsize=8)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"error by estimator, {part} ({int(seg[part].sum())} samples; whiskers 1.5 IQR)")
        ax.set_ylabel("error (rpm)")
        ax.grid(alpha=0.3)
    return fig


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _table(header, rows) -> str:
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _fmt(v) -> str:
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.1f}"


def write_report(result: dict, series: dict, out) -> Path:
    """Write `out` (.html: one page; .png: one figure per file, <stem>_<file>.png beside `out` when there
    are several files). `series` is evaluate_files(series_out=...). Returns the path written."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figs = {f: _png(_figure(f, s, result)) for f, s in series.items()}
    if out.suffix.lower() == ".png":
        if len(figs) == 1:
            out.write_bytes(next(iter(figs.values())))
            return out
        for f, data in figs.items():
            out.with_name(f"{out.stem}_{Path(f).stem}.png").write_bytes(data)
        return out.parent
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"--report must end in .html or .png, got {out.name!r}")
    names = list(dict.fromkeys(n for f in result["files"].values() for n in f["rmse_rpm"]))
    parts = ["<!doctype html><meta charset='utf-8'><title>bldc eval report</title>",
             "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}</style>",
             f"<h1>Speed estimation report</h1><p>RMSE in rpm against the encoder over the first {result['window']} "
             f"samples (100 Hz). Estimators run offline: {html.escape(', '.join(result['estimators']) or 'none')}; "
             "<code>omega_*</code> columns are estimates recorded in the file (live nodes, lab logs).</p>",
             "<h2>Overall</h2>",
             _table(["file"] + names, [[f] + [_fmt(e["rmse_rpm"].get(n)) for n in names] for f, e in result["files"].items()]
                    + [["overall (pooled)"] + [_fmt(result["overall"]["rmse_rpm"].get(n)) for n in names]])]
    for f, e in result["files"].items():
        parts.append(f"<h2>{html.escape(f)}</h2>")
        segs = e.get("segments", {})
        fn = list(e["rmse_rpm"])
        parts.append(_table(["segment", "samples"] + fn,
                            [[s, v["samples"]] + [_fmt(v["rmse_rpm"].get(n)) for n in fn] for s, v in segs.items()]))
        if f in figs:
            parts.append(f"<img alt='{html.escape(f)}' src='data:image/png;base64,{base64.b64encode(figs[f]).decode()}'>")
    parts.append("<h2>JSON summary</h2><pre>" + html.escape(json.dumps(result, indent=1)) + "</pre>")
    out.write_text("\n".join(parts))
    return out
