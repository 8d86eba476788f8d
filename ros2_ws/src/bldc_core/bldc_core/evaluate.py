"""`bldc eval`: run estimators causally over recordings at 100 Hz and score them the paper's way.

Recordings: lab CSVs, and bags (.mcap files or rosbag2 directories) when bldc_tools is installed (it
registers the reader). Estimates recorded in a file are scored too: the lab CSV's omega_meta /
omega_ekf / omega_obs and, in bags, one `omega_<name>` column per /bldc/estimate/<name> topic.
`segments` splits the scored window into steady state vs transients and speed bands (JSON key
`files.<file>.segments`); `--report` writes figures (bldc_tools.report).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .estimator import make_estimator, run_estimator
from .metrics import PAPER_WINDOW, score
from .recording import Recording, load_recording, write_csv
from .units import TS_ESTIMATOR_S

RECORDED = ("omega_meta", "omega_ekf", "omega_obs")

#: Segments (see `segments`). With a speed reference `r`: transient for SETTLE_S after each reference
#: step larger than STEP_RPM, steady otherwise. Without one (sim bags carry no /bldc/speed_ref): transient
#: where the encoder speed, smoothed over SMOOTH_S, changes faster than TRANSIENT_RPM_PER_S (+/- PAD_S).
#: Speed bands by |reference| (else |smoothed encoder speed|), edges BAND_EDGES_RPM.
STEP_RPM = 10.0
SETTLE_S = 1.0
TRANSIENT_RPM_PER_S = 100.0
SMOOTH_S = 0.25
PAD_S = 0.2
BAND_EDGES_RPM = (0.0, 50.0, 125.0, 250.0, 500.0, 1000.0)


def recorded_columns(rec) -> list[str]:
    """Estimates stored in a recording: RECORDED first, then any other omega_<name> column (bags)."""
    return [c for c in RECORDED if c in rec] + sorted(c for c in rec.columns if c.startswith("omega_") and c not in RECORDED)


def _load(path) -> Recording:
    """load_recording, plus bags: registers bldc_tools' MCAP reader if installed; a directory is a rosbag2 bag."""
    try:
        from bldc_tools.bag_recording import load_bag, register
        register()
    except ImportError:
        load_bag = None
    if Path(path).is_dir():
        if load_bag is None:
            raise ValueError(f"{path}: reading bags needs the bldc_tools package")
        return load_bag(path)
    return load_recording(path)


def segments(t, truth_rpm, ref_rpm=None, band_edges=BAND_EDGES_RPM) -> dict:
    """Boolean masks over the samples: 'steady', 'transient', and one per speed band ('50-125 rpm')."""
    t = np.asarray(t, float)
    w = np.asarray(truth_rpm, float)
    n = len(w)
    if n < 3:
        return {"steady": np.ones(n, bool), "transient": np.zeros(n, bool)}
    ts = float(np.median(np.diff(t)))
    ref = None if ref_rpm is None else np.asarray(ref_rpm, float)[:n]
    if ref is not None and len(ref) == n and np.isfinite(ref).mean() > 0.9:
        r = np.where(np.isfinite(ref), ref, np.nan)
        steps = np.flatnonzero(np.abs(np.diff(r)) > STEP_RPM) + 1
        fast = np.zeros(n, bool)
        for i in steps:
            fast[(t >= t[i]) & (t < t[i] + SETTLE_S)] = True
        level = np.abs(r)
    else:
        k = max(1, int(round(SMOOTH_S / ts)))
        ws = np.convolve(np.pad(w, (k // 2, k - 1 - k // 2), mode="edge"), np.ones(k) / k, mode="valid")
        fast = np.abs(np.gradient(ws, t)) > TRANSIENT_RPM_PER_S
        pad = int(round(PAD_S / ts))
        if pad and fast.any():
            fast = np.convolve(fast.astype(float), np.ones(2 * pad + 1), mode="same") > 0
        level = np.abs(ws)
    out = {"steady": ~fast, "transient": fast}
    edges = list(band_edges) + [np.inf]
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (level >= lo) & (level < hi)
        if m.any():
            out[f"{lo:g}-{hi:g} rpm" if np.isfinite(hi) else f"{lo:g}+ rpm"] = m
    return out


def score_segments(series: dict, window=PAPER_WINDOW, ref_rpm=None) -> dict:
    """{segment: {"samples": n, "rmse_rpm": {estimator: rmse}}} over the scored window."""
    t = np.asarray(series["t"], float)[:window]
    truth = np.asarray(series["omega"], float)[:window]
    ref = None if ref_rpm is None else np.asarray(ref_rpm, float)[:window]
    out = {}
    for seg, mask in segments(t, truth, ref).items():
        entry = {"samples": int(mask.sum()), "rmse_rpm": {}}
        for name, est in series.items():
            if name in ("t", "omega"):
                continue
            e = np.asarray(est, float)[:window][mask] - truth[mask]
            e = e[np.isfinite(e)]
            entry["rmse_rpm"][name] = round(float(np.sqrt(np.mean(e ** 2))), 3) if e.size else None
        out[seg] = entry
    return out


def to_estimator_rate(rec: Recording) -> Recording:
    """Decimate a faster stream (e.g. 1 kHz) to 100 Hz the way the estimator nodes do
    (estimator.Decimator: the first sample at or after each 10 ms of stamp time, re-locking after a
    gap), which for a clean stream is every 10th sample, as the lab logs."""
    from .estimator import Decimator

    ts = rec.ts_s
    if not np.isfinite(ts) or ts > 0.9 * TS_ESTIMATOR_S:
        return rec
    dec = Decimator(TS_ESTIMATOR_S)
    keep = np.fromiter((dec.accept(t) for t in np.asarray(rec["t"], float)), bool, len(rec))
    return Recording({k: v[keep] for k, v in rec.columns.items()}, rec.name, dict(rec.meta))


def evaluate_files(paths, estimators, window=PAPER_WINDOW, estimates_out=None, options=None,
                   series_out: dict | None = None) -> dict:
    """Score `estimators` (run offline) and the estimates recorded in each file; `series_out`, if given,
    receives {file name: {"t", "omega", <estimator>: rpm array, ...}} at 100 Hz (for reports)."""
    options = options or {}
    built = {name: make_estimator(name, **options.get(name, {})) for name in estimators}
    result = {"window": window, "estimators": list(estimators), "files": {}}
    pooled = {}
    for path in paths:
        rec = to_estimator_rate(_load(path))
        truth = rec["omega"]
        entry = {"rmse_rpm": {}, "mae_rpm": {}, "max_rpm": {}, "samples": int(min(len(rec), window))}
        series = {"t": rec["t"], "omega": truth}
        for name, est in built.items():
            series[name] = run_estimator(est, rec)
        for col in recorded_columns(rec):
            series[col] = rec[col]
        for name, est_rpm in series.items():
            if name in ("t", "omega"):
                continue
            s = score(est_rpm, truth, window)
            for key in ("rmse_rpm", "mae_rpm", "max_rpm"):
                entry[key][name] = round(s[key], 3)
            e = (np.asarray(est_rpm)[:window] - truth[:window])
            pooled.setdefault(name, []).append(e[np.isfinite(e)])  # as score(): missing estimates are not scored
        entry["segments"] = score_segments(series, window, rec["r"] if "r" in rec else None)
        result["files"][Path(path).name] = entry
        if series_out is not None:
            series_out[Path(path).name] = dict(series, **({"_ref": rec["r"]} if "r" in rec else {}))
        if estimates_out:
            out = Path(estimates_out) / f"{Path(path).stem}_estimates.csv"
            write_csv(Recording({k: np.asarray(v, float) for k, v in series.items()}, out.stem), out)
    result["overall"] = {"rmse_rpm": {k: round(float(np.sqrt(np.mean(np.concatenate(v) ** 2))), 3) for k, v in pooled.items()},
                         "mean_file_rmse_rpm": {k: round(float(np.mean([f["rmse_rpm"][k] for f in result["files"].values()
                                                                        if k in f["rmse_rpm"]])), 3) for k in pooled}}
    return result


def format_table(result: dict) -> str:
    seen = {c for f in result["files"].values() for c in f["rmse_rpm"]} - set(result["estimators"])
    names = result["estimators"] + [c for c in RECORDED if c in seen] + sorted(seen - set(RECORDED))
    w = max([len(n) for n in result["files"]] + [8])
    cw = [max(12, len(n) + 2) for n in names]
    lines = [f"RMSE (rpm) over the first {result['window']} samples".ljust(w + 2),
             "file".ljust(w) + "".join(f"{n:>{c}}" for n, c in zip(names, cw))]
    for fname, f in result["files"].items():
        lines.append(fname.ljust(w) + "".join(f"{f['rmse_rpm'].get(n, float('nan')):>{c}.1f}" for n, c in zip(names, cw)))
    lines.append("overall".ljust(w) + "".join(f"{result['overall']['rmse_rpm'].get(n, float('nan')):>{c}.1f}"
                                             for n, c in zip(names, cw)))
    return "\n".join(lines)


def format_segments(result: dict) -> str:
    """RMSE (rpm) by segment, one block per file."""
    lines = []
    for fname, f in result["files"].items():
        segs = f.get("segments", {})
        names = list(f["rmse_rpm"])
        w = max([len(s) for s in segs] + [12])
        cw = [max(12, len(n) + 2) for n in names]
        lines.append(f"{fname}: RMSE (rpm) by segment")
        lines.append("segment".ljust(w) + f"{'samples':>9}" + "".join(f"{n:>{c}}" for n, c in zip(names, cw)))
        for seg, e in segs.items():
            vals = "".join(f"{(e['rmse_rpm'].get(n) if e['rmse_rpm'].get(n) is not None else float('nan')):>{c}.1f}"
                           for n, c in zip(names, cw))
            lines.append(seg.ljust(w) + f"{e['samples']:>9}" + vals)
    return "\n".join(lines)


def register(sub, bench):
    ev = sub.add_parser("eval", help="score estimators on recordings (CSV or bag) against the encoder")
    ev.add_argument("files", nargs="+", help="recordings in the lab CSV format (or bags)")
    ev.add_argument("--estimators", default="icl,ekf", help="comma-separated: icl, icl_high, ekf")
    ev.add_argument("--window", type=int, default=PAPER_WINDOW, help="samples scored from the start (paper: 2000)")
    ev.add_argument("--json", help="write the JSON summary here")
    ev.add_argument("--estimates-out", help="directory for one CSV of estimates per input file")
    ev.add_argument("--checkpoint", help="checkpoint for the icl estimator (default: shipped)")
    ev.add_argument("--segments", action="store_true", help="also print RMSE by segment (steady/transient, speed bands)")
    ev.add_argument("--report", help="write a report: .html (figures + tables) or .png (figures); needs bldc_tools")
    ev.set_defaults(func=cmd_eval)


def cmd_eval(args):
    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    opts = {"icl": {"checkpoint": args.checkpoint}} if args.checkpoint else {}
    series = {} if getattr(args, "report", None) else None
    res = evaluate_files(args.files, names, args.window, args.estimates_out, opts, series_out=series)
    print(format_table(res))
    if getattr(args, "segments", False):
        print(format_segments(res))
    if getattr(args, "report", None):
        try:
            from bldc_tools.report import write_report
        except ImportError:
            raise ValueError("--report needs the bldc_tools package (ros2_ws/src/bldc_tools)") from None
        print(f"report: {write_report(res, series, args.report)}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(0)
