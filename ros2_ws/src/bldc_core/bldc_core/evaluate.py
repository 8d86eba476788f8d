"""`bldc eval`: run estimators causally over recordings at 100 Hz and score them the paper's way."""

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


def to_estimator_rate(rec: Recording) -> Recording:
    """Decimate a faster stream (e.g. 1 kHz) to 100 Hz by taking every n-th sample, as the lab logs."""
    ts = rec.ts_s
    if not np.isfinite(ts) or ts > 0.9 * TS_ESTIMATOR_S:
        return rec
    step = int(round(TS_ESTIMATOR_S / ts))
    return Recording({k: v[::step] for k, v in rec.columns.items()}, rec.name, dict(rec.meta))


def evaluate_files(paths, estimators, window=PAPER_WINDOW, estimates_out=None, options=None) -> dict:
    options = options or {}
    built = {name: make_estimator(name, **options.get(name, {})) for name in estimators}
    result = {"window": window, "estimators": list(estimators), "files": {}}
    pooled = {}
    for path in paths:
        rec = to_estimator_rate(load_recording(path))
        truth = rec["omega"]
        entry = {"rmse_rpm": {}, "mae_rpm": {}, "max_rpm": {}, "samples": int(min(len(rec), window))}
        series = {"t": rec["t"], "omega": truth}
        for name, est in built.items():
            series[name] = run_estimator(est, rec)
        for col in RECORDED:
            if col in rec:
                series[col] = rec[col]
        for name, est_rpm in series.items():
            if name in ("t", "omega"):
                continue
            s = score(est_rpm, truth, window)
            for key in ("rmse_rpm", "mae_rpm", "max_rpm"):
                entry[key][name] = round(s[key], 3)
            e = (np.asarray(est_rpm)[:window] - truth[:window])
            pooled.setdefault(name, []).append(e)
        result["files"][Path(path).name] = entry
        if estimates_out:
            out = Path(estimates_out) / f"{Path(path).stem}_estimates.csv"
            write_csv(Recording({k: np.asarray(v, float) for k, v in series.items()}, out.stem), out)
    result["overall"] = {"rmse_rpm": {k: round(float(np.sqrt(np.mean(np.concatenate(v) ** 2))), 3) for k, v in pooled.items()},
                         "mean_file_rmse_rpm": {k: round(float(np.mean([f["rmse_rpm"][k] for f in result["files"].values()
                                                                        if k in f["rmse_rpm"]])), 3) for k in pooled}}
    return result


def format_table(result: dict) -> str:
    names = result["estimators"] + [c for c in RECORDED if any(c in f["rmse_rpm"] for f in result["files"].values())]
    w = max([len(n) for n in result["files"]] + [8])
    lines = [f"RMSE (rpm) over the first {result['window']} samples".ljust(w + 2),
             "file".ljust(w) + "".join(f"{n:>12}" for n in names)]
    for fname, f in result["files"].items():
        lines.append(fname.ljust(w) + "".join(f"{f['rmse_rpm'].get(n, float('nan')):>12.1f}" for n in names))
    lines.append("overall".ljust(w) + "".join(f"{result['overall']['rmse_rpm'].get(n, float('nan')):>12.1f}" for n in names))
    return "\n".join(lines)


def register(sub, bench):
    ev = sub.add_parser("eval", help="score estimators on recordings (CSV or bag) against the encoder")
    ev.add_argument("files", nargs="+", help="recordings in the lab CSV format (or bags)")
    ev.add_argument("--estimators", default="icl,ekf", help="comma-separated: icl, icl_high, ekf")
    ev.add_argument("--window", type=int, default=PAPER_WINDOW, help="samples scored from the start (paper: 2000)")
    ev.add_argument("--json", help="write the JSON summary here")
    ev.add_argument("--estimates-out", help="directory for one CSV of estimates per input file")
    ev.add_argument("--checkpoint", help="checkpoint for the icl estimator (default: shipped)")
    ev.set_defaults(func=cmd_eval)


def cmd_eval(args):
    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    opts = {"icl": {"checkpoint": args.checkpoint}} if args.checkpoint else {}
    res = evaluate_files(args.files, names, args.window, args.estimates_out, opts)
    print(format_table(res))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(0)
