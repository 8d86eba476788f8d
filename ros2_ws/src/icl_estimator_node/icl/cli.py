"""`bldc train`, `bldc icl export-onnx` and `bldc bench icl`."""

from __future__ import annotations

import json
import time
from pathlib import Path

from bldc_core.cli import emit_json


def register(sub, bench):
    tr = sub.add_parser("train", help="train the transformer on simulated motors (never on real data)")
    tr.add_argument("--config", help="JSON file with TrainConfig fields (see icl/train.py); defaults otherwise")
    tr.add_argument("--out", required=True, help="checkpoint path (best by validation); <out>.last.pt is resumable")
    tr.add_argument("--resume", help="checkpoint (.last.pt) to continue from")
    tr.add_argument("--steps", type=int, help="override the number of optimiser steps")
    tr.add_argument("--high-speed", action="store_true", help="0-4000 rpm training profiles")
    tr.set_defaults(func=cmd_train)

    ic = sub.add_parser("icl", help="transformer estimator tools")
    icsub = ic.add_subparsers(dest="icl_command", metavar="ACTION")
    ex = icsub.add_parser("export-onnx", help="export a checkpoint to ONNX and check it against torch")
    ex.add_argument("checkpoint")
    ex.add_argument("--out", required=True)
    ex.set_defaults(func=cmd_export)

    se = icsub.add_parser("sim-eval", help="RMSE on held-out simulated motors, by speed band")
    se.add_argument("--checkpoint", help="default: the shipped checkpoint for the speed range")
    se.add_argument("--high-speed", action="store_true", help="250-2500 rpm steps (default 50-400 rpm)")
    se.add_argument("--n", type=int, default=200)
    se.add_argument("--effects", default="lab", choices=("none", "lab"))
    se.add_argument("--no-lock", action="store_true", help="the model's output alone, without the checkpoint's phase lock")
    se.add_argument("--seed", type=int, default=None, help="motor draw (default: the held-out test seed)")
    se.add_argument("--json", default=None)
    se.set_defaults(func=cmd_sim_eval)

    tl = icsub.add_parser("tune-lock", help="choose the high-speed phase lock on simulated validation motors")
    tl.add_argument("checkpoint", help="checkpoint to update in place")
    tl.add_argument("--n", type=int, default=100, help="validation motors (seed icl.simeval.VALIDATION_SEED)")
    tl.add_argument("--grid-rpm", default="0,25,50,100,200", help="max_step_rpm values to try")
    tl.add_argument("--json", default=None)
    tl.set_defaults(func=cmd_tune_lock)

    tf = icsub.add_parser("tune-filter", help="choose the output low-pass time constant on the validation recording")
    tf.add_argument("checkpoint", help="checkpoint to update in place")
    tf.add_argument("--on", nargs="+", default=["../shared/real/inertia13_exp07_lowspeed.csv"],
                    help="recordings to tune on (the paper's validation disk only)")
    tf.add_argument("--grid-ms", default="0,10,20,30,40,50,60,80,100,120,150,200")
    tf.set_defaults(func=cmd_tune_filter)

    cu = icsub.add_parser("curve", help="plot validation RMSE vs training wall time from a checkpoint's history")
    cu.add_argument("checkpoint", help="preferably <run>.last.pt (full history)")
    cu.add_argument("--out", required=True, help="PNG")
    cu.set_defaults(func=cmd_curve)

    sh = icsub.add_parser("ship", help="install a trained checkpoint as the shipped one (+ its ONNX twin)")
    sh.add_argument("checkpoint")
    sh.add_argument("--kind", choices=("low", "high"), required=True)
    sh.set_defaults(func=cmd_ship)

    b = bench.add_parser("icl", help="per-step inference latency of the streaming estimator")
    b.add_argument("--checkpoint", help="default: the shipped low-speed checkpoint")
    b.add_argument("--steps", type=int, default=3000)
    b.add_argument("--backend", default="auto", choices=("auto", "torch", "numpy", "onnx"))
    b.add_argument("--json", default="-")
    b.set_defaults(func=cmd_bench)


def cmd_train(args):
    from .train import TrainConfig, train

    cfg = TrainConfig.from_file(args.config) if args.config else TrainConfig()
    if args.steps:
        cfg.steps = args.steps
    if args.high_speed:
        cfg.high_speed = True
    out = Path(args.out)
    best, history = train(cfg, out, resume=args.resume)
    print(json.dumps({"out": str(out), "best": best, "last": history[-1] if history else None}))
    return 0


def cmd_sim_eval(args):
    from .phaselock import lock_of
    from .simeval import HELD_OUT_SEED, sim_eval
    from .stream import default_checkpoint
    from .train import load_checkpoint

    model, norm, meta = load_checkpoint(args.checkpoint or default_checkpoint("high" if args.high_speed else "low"))
    lock = None if args.no_lock else lock_of(meta, norm)
    res = sim_eval(model, norm, args.n, args.high_speed, args.effects,
                   HELD_OUT_SEED if args.seed is None else args.seed, lock=lock)
    emit_json(res, args.json)
    return 0


def cmd_tune_lock(args):
    import torch

    from .infer import rollout
    from .phaselock import PhaseLock
    from .simeval import VALIDATION_SEED, score_eval, simulate_eval_set
    from .train import load_checkpoint, update_checkpoint

    model, norm, _ = load_checkpoint(args.checkpoint)
    if not norm.demodulate_pole_pairs:
        raise SystemExit(f"{args.checkpoint}: the phase lock is for high-speed (demodulating) checkpoints only")
    torch.set_num_threads(1)
    log, truth, profile = simulate_eval_set(args.n, True, seed=VALIDATION_SEED)
    sig = [log[s] for s in ("ia", "ib", "va", "vb")]
    table = {"model_only": score_eval(rollout(model, *sig, norm), truth, True)["rmse_rpm"]}
    for step in (float(x) for x in args.grid_rpm.split(",")):
        table[step] = score_eval(rollout(model, *sig, norm, lock=PhaseLock.for_model(norm, max_step_rpm=step)),
                                 truth, True)["rmse_rpm"]
    best = min((k for k in table if k != "model_only"), key=table.get)
    lock = PhaseLock.for_model(norm, max_step_rpm=best)
    entries = {"phase_lock": {k: v for k, v in lock.to_dict().items() if k not in ("pole_pairs", "ts_s")},
               "phase_lock_tuning": {"seed": VALIDATION_SEED, "n_motors": args.n, "profile": profile,
                                     "rmse_rpm_by_max_step_rpm": {str(k): v for k, v in table.items()}}}
    update_checkpoint(args.checkpoint, **entries)
    emit_json({"checkpoint": str(args.checkpoint), "phase_lock": entries["phase_lock"], **entries["phase_lock_tuning"]},
              args.json)
    return 0


def cmd_tune_filter(args):
    import numpy as np
    from scipy.signal import lfilter

    from bldc_core.estimator import run_estimator
    from bldc_core.metrics import score
    from bldc_core.recording import load_recording
    from bldc_core.units import TS_ESTIMATOR_S

    from .stream import IclEstimator
    from .train import update_checkpoint

    est = IclEstimator(args.checkpoint, output_tau_s=0.0)
    recs = [load_recording(p) for p in args.on]
    raws = [run_estimator(est, r) for r in recs]
    grid = [float(x) / 1000 for x in args.grid_ms.split(",")]
    table = {}
    for tau in grid:
        a = TS_ESTIMATOR_S / (TS_ESTIMATOR_S + tau)
        table[tau] = float(np.mean([score(lfilter([a], [1, a - 1], raw), r["omega"])["rmse_rpm"]
                                    for raw, r in zip(raws, recs)]))
    best = min(table, key=table.get)
    update_checkpoint(args.checkpoint, output_tau_s=best,
                      output_tau_tuning={"on": [Path(p).name for p in args.on], "rmse_rpm_by_tau_s": table})
    print(json.dumps({"checkpoint": str(args.checkpoint), "output_tau_s": best,
                      "rmse_rpm_by_tau_ms": {round(k * 1000): round(v, 2) for k, v in table.items()}}))
    return 0


def cmd_curve(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    hist = torch.load(args.checkpoint, map_location="cpu", weights_only=False)["history"]
    t = [h["wall_s"] / 60 for h in hist]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for key in sorted({k for h in hist for k in h if k.startswith("real_rmse_rpm.")}):
        ax.plot(t, [h.get(key) for h in hist], "o-", label=key.split(".", 1)[1] + " (real, raw output)")
    ax.plot(t, [h["sim_rmse_rpm"] for h in hist], "s--", label="simulated validation motors")
    ax.set_xlabel("training wall time (min, 2-core CPU)")
    ax.set_ylabel("RMSE (rpm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(json.dumps({"out": args.out, "points": [{"min": round(a, 2), **{k: round(v, 2) for k, v in h.items()
                                                                         if isinstance(v, float)}} for a, h in zip(t, hist)]}))
    return 0


def cmd_ship(args):
    import shutil

    from .stream import CHECKPOINTS, export_onnx, onnx_path_for

    dest = Path(__file__).parent / "checkpoints" / CHECKPOINTS[args.kind]
    shutil.copyfile(args.checkpoint, dest)
    for old in dest.parent.glob(f"{dest.stem}-*.onnx"):
        old.unlink()
    twin = onnx_path_for(dest)
    err = export_onnx(dest, twin)
    print(json.dumps({"shipped": str(dest), "onnx": str(twin), "max_abs_diff_vs_torch": err}))
    return 0 if err <= 1e-5 else 1


def cmd_export(args):
    from .stream import export_onnx

    err = export_onnx(args.checkpoint, args.out)
    print(json.dumps({"out": args.out, "max_abs_diff_vs_torch": err}))
    return 0 if err <= 1e-5 else 1


def cmd_bench(args):
    import numpy as np

    from bldc_core.estimator import Sample

    from .stream import IclEstimator, default_checkpoint

    ck = args.checkpoint or default_checkpoint("low")
    est = IclEstimator(ck, backend=args.backend)
    rng = np.random.default_rng(0)
    times = []
    for k in range(args.steps):
        th = 0.2 * k
        s = Sample(k * 0.01, 2 * np.cos(th), 2 * np.sin(th), 0.1 * np.cos(th) + 0.01 * rng.standard_normal(),
                   0.1 * np.sin(th))
        t0 = time.perf_counter()
        est.step(s)
        times.append(time.perf_counter() - t0)
    t = np.array(times[100:]) * 1e3
    out = {"bench": "icl", "backend": est.backend, "checkpoint": str(ck), "steps": len(t), "threads": 1,
           "median_ms": round(float(np.median(t)), 4), "p99_ms": round(float(np.percentile(t, 99)), 4),
           "mean_ms": round(float(t.mean()), 4), "bar_median_ms": 0.3, "bar_p99_ms": 1.0}
    out["pass"] = out["median_ms"] <= 0.3 and out["p99_ms"] <= 1.0
    emit_json(out, args.json)
    return 0
