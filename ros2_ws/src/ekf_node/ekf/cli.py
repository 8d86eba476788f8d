"""`bldc ekf calibrate|tune|eval` and `bldc bench ekf` (all print JSON)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

#: the paper's validation recording: the only real file that may steer tuning
VALIDATION_PREFIX = "inertia13"


def register(sub, bench):
    ekf = sub.add_parser("ekf", help="EKF baseline: calibrate the motor model, tune Q/P0, evaluate")
    es = ekf.add_subparsers(dest="ekf_command", metavar="ACTION")

    cal = es.add_parser("calibrate", help="identify Rs, Ls, psi, J (+ friction) from recorded runs (encoder as reference)")
    cal.add_argument("recordings", nargs="+", help="CSV recordings in the lab format (use the validation run only)")
    cal.add_argument("--pole-pairs", type=int, default=7)
    cal.add_argument("--base", help="EKF config JSON the identified parameters go into (default: the shipped one)")
    cal.add_argument("--out", help="write the EKF config with the identified parameters here")
    cal.add_argument("--allow-test-files", action="store_true",
                     help=f"allow recordings other than the validation run ({VALIDATION_PREFIX}*)")
    cal.set_defaults(func=cmd_calibrate)

    tu = es.add_parser("tune", help="tune Q and P0 by optimisation (Optuna TPE) on the validation run")
    tu.add_argument("recording", help=f"the validation recording ({VALIDATION_PREFIX}*.csv)")
    tu.add_argument("--config", help="EKF config JSON to start from (the motor model; default: the shipped one)")
    tu.add_argument("--trials", type=int, default=200)
    tu.add_argument("--seed", type=int, default=0)
    tu.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    tu.add_argument("--restart-weight", type=float, default=0.5, help="weight of the re-acquisition term")
    tu.add_argument("--sims", type=int, default=2,
                    help="simulated runs of the identified motor (lab-like start-ups) added to the objective; 0 = none")
    tu.add_argument("--sim-weight", type=float, default=0.5, help="weight of the simulated runs' mean RMSE")
    tu.add_argument("--out", help="write the tuned EKF config JSON here")
    tu.add_argument("--allow-test-files", action="store_true")
    tu.set_defaults(func=cmd_tune)

    ev = es.add_parser("eval", help="RMSE of the EKF on recordings (first 2000 samples) vs omega_ekf")
    ev.add_argument("recordings", nargs="*", help="CSV recordings (default: every file of the real-data folder)")
    ev.add_argument("--config", help="EKF config JSON (default: the shipped one)")
    ev.set_defaults(func=cmd_eval)
    ekf.set_defaults(func=lambda a: ekf.print_help() or 2)

    b = bench.add_parser("ekf", help="EKF step time on one CPU thread and RMSE on each real file")
    b.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here too (default stdout only)")
    b.add_argument("--config", help="EKF config JSON (default: the shipped one)")
    b.add_argument("--real-dir", help="folder of real CSVs (default: $BLDC_REAL_DIR or the nearest shared/real)")
    b.add_argument("--repeats", type=int, default=5, help="passes over the timing recording")
    b.set_defaults(func=cmd_bench)


# --- helpers -----------------------------------------------------------------------------------------

def real_dir(explicit: str | None = None) -> Path | None:
    if explicit:
        return Path(explicit)
    env = os.environ.get("BLDC_REAL_DIR")
    if env:
        return Path(env)
    for base in (Path.cwd(), Path(__file__).resolve().parent):
        for p in (base, *base.parents):
            if (p / "shared" / "real").is_dir():
                return p / "shared" / "real"
    return None


def real_files(explicit: str | None = None) -> list[Path]:
    d = real_dir(explicit)
    files = sorted(d.glob("*.csv")) if d is not None and d.is_dir() else []
    if not files:
        raise FileNotFoundError(f"no real recordings found (looked in {d}); pass --real-dir or set BLDC_REAL_DIR")
    return files


def _guard_validation(paths, allow: bool):
    bad = [str(p) for p in paths if not Path(p).name.startswith(VALIDATION_PREFIX)]
    if bad and not allow:
        raise ValueError(f"{', '.join(bad)}: only the validation run ({VALIDATION_PREFIX}*) may be used for "
                         "calibration/tuning; the other real files are test files (--allow-test-files to override)")


def _emit(doc: dict, path: str | None = None) -> None:
    from bldc_core.cli import emit_json

    emit_json(doc, path, default=float)


def evaluate_files(cfg, files) -> dict:
    """{file stem: {rmse_rpm, omega_ekf_rmse_rpm, resets, pass}} over the paper's window."""
    from bldc_core.metrics import score
    from bldc_core.recording import read_csv

    from .calibrate import _samples, run_rpm

    out = {}
    for f in files:
        rec = read_csv(f)
        est, resets = run_rpm(cfg, _samples(rec))
        row = {"rmse_rpm": round(score(est, rec["omega"])["rmse_rpm"], 2), "resets": resets}
        if "omega_ekf" in rec:
            row["omega_ekf_rmse_rpm"] = round(score(rec["omega_ekf"], rec["omega"])["rmse_rpm"], 2)
            row["pass"] = row["rmse_rpm"] < row["omega_ekf_rmse_rpm"]
        out[rec.name] = row
    return out


# --- commands -----------------------------------------------------------------------------------------

def cmd_calibrate(args):
    from dataclasses import replace

    from bldc_core.recording import read_csv

    from .calibrate import identify_motor
    from .filter import load_config, save_config

    _guard_validation(args.recordings, args.allow_test_files)
    recs = [read_csv(p) for p in args.recordings]
    res = identify_motor(recs, args.pole_pairs)
    doc = {"recordings": [Path(p).name for p in args.recordings], **res}
    if args.out:
        cfg = replace(load_config(args.base), pole_pairs=args.pole_pairs,
                      **{k: v for k, v in res["params"].items() if k in ("rs_ohm", "ls_h", "psi_wb")})
        save_config(cfg, args.out, meta={"calibration": {"recordings": doc["recordings"], **res["params"]}})
        doc["out"] = args.out
    _emit(doc)
    return 0


def cmd_tune(args):
    from bldc_core.recording import read_csv

    from .calibrate import simulated_experiments, tune
    from .filter import load_config, save_config

    _guard_validation([args.recording], args.allow_test_files)
    base = load_config(args.config)
    base_meta = {}
    if args.config:
        base_meta = {k: v for k, v in json.loads(Path(args.config).read_text()).get("meta", {}).items()
                     if k != "tuning"}
    rec = read_csv(args.recording)
    calib = base_meta.get("calibration", {})
    sim_params = {"rs_ohm": base.rs_ohm, "ls_h": base.ls_h, "psi_wb": base.psi_wb,
                  "coulomb_nm": calib.get("coulomb_nm", 0.0)}
    sims = simulated_experiments(sim_params, n=args.sims, seed=args.seed) if args.sims > 0 else []
    res = tune(base, rec, n_trials=args.trials, seed=args.seed, timeout_s=args.timeout,
               restart_weight=args.restart_weight, sims=sims, sim_weight=args.sim_weight,
               log=lambda m: print(m, file=sys.stderr) if sys.stderr.isatty() else None)
    meta = {"tuning": {"recording": Path(args.recording).name, "sampler": "optuna TPE", "trials": res["n_trials"],
                       "seed": args.seed, "restart_weight": args.restart_weight,
                       "simulated_runs": {"n": len(sims), "weight": args.sim_weight, "motor": sim_params},
                       "wall_s": res["wall_s"], "best": res["best"], "best_log10": res["best_log10"]}}
    meta.update(base_meta)
    if args.out:
        save_config(res["config"], args.out, meta=meta)
    _emit({"out": args.out, **meta["tuning"]})
    return 0


def cmd_eval(args):
    from .filter import load_config

    cfg = load_config(args.config)
    files = [Path(p) for p in args.recordings] or real_files()
    _emit({"config": args.config or "shipped default", "files": evaluate_files(cfg, files)})
    return 0


def cmd_bench(args):
    import numpy as np

    from bldc_core.recording import read_csv

    from .calibrate import _samples
    from .filter import EKF, load_config

    cfg = load_config(args.config)
    files = real_files(args.real_dir)
    timing_file = next((f for f in files if f.name.startswith(VALIDATION_PREFIX)), files[0])
    samples = _samples(read_csv(timing_file))
    ekf = EKF(cfg)
    clock = time.perf_counter_ns
    times = []
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if affinity:  # one CPU: the filter is scalar / 4x4 numpy and must not lean on a thread pool
        os.sched_setaffinity(0, {min(affinity)})
    try:
        for _ in range(max(1, args.repeats)):
            ekf.reset()
            for s in samples:
                t0 = clock()
                ekf.step(s)
                times.append(clock() - t0)
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
    t_us = np.asarray(times) / 1e3
    rows = evaluate_files(cfg, files)
    median = float(np.median(t_us))
    out = {"bench": "ekf", "step_rate_hz": 100, "threads": 1, "timing_recording": timing_file.name,
           "steps_timed": int(t_us.size), "median_step_us": round(median, 2),
           "p99_step_us": round(float(np.percentile(t_us, 99)), 2), "max_step_us": round(float(t_us.max()), 2),
           "bar_median_step_us": 100.0, "timing_pass": median <= 100.0,
           "rmse_rpm": rows, "rmse_pass": all(r.get("pass", True) for r in rows.values())}
    out["pass"] = out["timing_pass"] and out["rmse_pass"]
    _emit(out, args.json)
    return 0 if out["pass"] else 1


if __name__ == "__main__":
    sys.exit(0)
