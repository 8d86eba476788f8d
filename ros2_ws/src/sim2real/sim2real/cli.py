"""`bldc diagnose`, `bldc diagnose-finetune` and `bldc bench diagnose`."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(sub, bench):
    d = sub.add_parser("diagnose", help="sim-to-real gap diagnosis: where the gap lies, which effect causes it, "
                                        "how far it shrinks")
    d.add_argument("recordings", nargs="+", help="fitting recordings (lab CSV or any format load_recording reads)")
    d.add_argument("--holdout", nargs="*", default=[], help="held-out recordings (effect parameters frozen there)")
    d.add_argument("--json", required=True, help="write the diagnosis JSON here ('-' = stdout)")
    d.add_argument("--report", help="write figures (PNG) and index.md to this directory")
    d.add_argument("--candidates", help="comma-separated subset of the effect library (default: all)")
    d.add_argument("--noise-reaction", choices=("auto", "on", "off"), default="auto",
                   help="fit the current loop's reaction to measurement noise as a nuisance (default: when the data shows it)")
    d.add_argument("--closed-loop", choices=("on", "off"), default="on",
                   help="replay the recorded reference through the simulated speed controller for every model "
                        "(iq_loop_a, current_model_a in the gap dicts; costs two simulator batches)")
    d.set_defaults(func=cmd_diagnose)

    f = sub.add_parser("diagnose-finetune", help="fine-tune the transformer on the simulator with the diagnosed "
                                                 "effect and measure its real-data RMSE change on held-out recordings")
    f.add_argument("--diagnosis", help="JSON written by `bldc diagnose` (takes its verdict and fitted parameters)")
    f.add_argument("--effect", help="effect name (instead of --diagnosis)")
    f.add_argument("--param", action="append", metavar="FIELD=VALUE", help="effect parameter (with --effect)")
    f.add_argument("--val", nargs="+", required=True, help="checkpoint-selection recordings (the validation disk only)")
    f.add_argument("--holdout", nargs="+", required=True, help="recordings scored at the end")
    f.add_argument("--steps", type=int, default=1500)
    f.add_argument("--n-traj", type=int, default=600)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--no-control", action="store_true", help="skip the control fine-tune without the effect")
    f.add_argument("--out-dir", help="keep the fine-tuned checkpoints here")
    f.add_argument("--json", required=True)
    f.set_defaults(func=cmd_finetune)

    b = bench.add_parser("diagnose", help="withheld-effect validation: simulated recordings with one hidden effect, "
                                          "diagnosed blind (with and without the true effect among the candidates)")
    b.add_argument("--n-per-class", type=int, default=4, help="cases per class (10 classes)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here (default stdout)")
    b.add_argument("--rows", action="store_true", help="keep the per-case rows in the JSON")
    b.set_defaults(func=cmd_bench)


def _write(obj, dest):
    from bldc_core.cli import emit_json

    emit_json(obj, dest, echo=False)


def cmd_diagnose(args):
    from bldc_core.recording import load_recording

    from .diagnose import run_diagnosis, to_json
    from .effects_fit import CANDIDATES

    cands = CANDIDATES
    if args.candidates:
        cands = tuple(c.strip() for c in args.candidates.split(",") if c.strip())
        bad = [c for c in cands if c not in CANDIDATES]
        if bad:
            raise ValueError(f"unknown candidate(s) {', '.join(bad)}; the library has {', '.join(CANDIDATES)}")
    t0 = time.time()
    fit = [load_recording(p) for p in args.recordings]
    ho = [load_recording(p) for p in args.holdout or []]
    noise = {"auto": "auto", "on": True, "off": False}[args.noise_reaction]
    res = run_diagnosis(fit, ho, cands, noise=noise, closed_loop=args.closed_loop == "on")
    if args.report:
        from .report import write_report

        res["report"] = {"dir": args.report, "figures": write_report(res, args.report)}
    out = to_json(res)
    out["wall_s_total"] = round(time.time() - t0, 3)
    _write(out, args.json)
    if args.json not in (None, "-"):
        v = out["gap"].get("holdout", out["gap"]["fit"])
        print(json.dumps({"verdict": out["verdict"], "confidence": out["confidence"],
                          "gap": {k: {"current_a": x.get("current_a"), "speed_rpm": x.get("speed_rpm"),
                                      "current_model_a": x.get("current_model_a")}
                                  for k, x in v.items() if isinstance(x, dict) and "current_a" in x},
                          "wall_s": out["wall_s_total"], "json": args.json}))
    return 0


def cmd_finetune(args):
    from bldc_core.cli import parse_assignments
    from bldc_core.recording import load_recording

    from .finetune import estimator_gap

    if args.diagnosis:
        diag = json.loads(Path(args.diagnosis).read_text())
        effect = diag["verdict"]
        ent = next((e for e in diag["effects"] if e["name"] == effect), None)
        params = dict(ent.get("params", {})) if ent else {}
    elif args.effect:
        effect, params = args.effect, parse_assignments(args.param, "effect parameter")
    else:
        raise ValueError("give --diagnosis DIAGNOSIS.json or --effect NAME --param FIELD=VALUE")
    if effect in ("none", "parameter_mismatch"):
        raise ValueError(f"verdict {effect!r} has no effect to add to the simulator")
    val = [load_recording(p) for p in args.val]
    ho = [load_recording(p) for p in args.holdout]
    out = estimator_gap(effect, params, val, ho, args.steps, args.n_traj, args.seed, args.out_dir,
                        log=lambda m: print(m, file=sys.stderr, flush=True), control=not args.no_control)
    _write(out, args.json)
    return 0


def cmd_bench(args):
    from .withheld import run_benchmark

    out = run_benchmark(args.n_per_class, args.seed, log=lambda m: print(m, file=sys.stderr, flush=True))
    if not args.rows:
        out = {k: v for k, v in out.items() if k != "rows"}
    _write(out, args.json)
    return 0 if out["bars"]["top1_ge_0.85"] else 1
