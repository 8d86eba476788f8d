"""`bldc sim run|dataset` and `bldc bench sim`."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from bldc_core.cli import emit_json


def register(sub, bench):
    sim = sub.add_parser("sim", help="simulate the motor")
    simsub = sim.add_subparsers(dest="sim_command", metavar="ACTION")
    from bldc_sim_node.bench import register as register_node  # `sim node`, `bench sim-node` (rclpy on use)

    register_node(simsub, bench)

    run = simsub.add_parser("run", help="one closed-loop run written in the lab's CSV format")
    run.add_argument("--profile", default="fixed", help="training | random_steps | fixed | file")
    run.add_argument("--ref-file", help="CSV with columns t (s), r (rpm) for --profile file")
    run.add_argument("--duration", type=float, default=None, help="seconds (profile default if unset)")
    run.add_argument("--high-speed", action="store_true", help="0-4000 rpm (training) / 250-2500 rpm (steps)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--param", action="append", metavar="SECTION.FIELD=VALUE",
                     help="override a motor/load/controller parameter, e.g. motor.rs_ohm=0.3")
    run.add_argument("--effect", action="append", metavar="FIELD=VALUE", help="switch on an effect, e.g. dead_time_v=0.5")
    run.add_argument("--rate", choices=("100", "1000"), default="100", help="log rate in Hz")
    run.add_argument("--out", required=True, help="output CSV")
    run.set_defaults(func=cmd_run)

    ds = simsub.add_parser("dataset", help="many randomised runs as npz shards (training data)")
    ds.add_argument("--n", type=int, default=1000)
    ds.add_argument("--duration", type=float, default=5.0)
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--high-speed", action="store_true")
    ds.add_argument("--profile", default="training", help="training | random_steps")
    ds.add_argument("--effects", default="none", choices=("none", "lab"), help="domain randomisation of effects")
    ds.add_argument("--shard-size", type=int, default=250)
    ds.add_argument("--workers", type=int, default=None)
    ds.add_argument("--out", required=True)
    ds.set_defaults(func=cmd_dataset)
    va = simsub.add_parser("validate", help="voltage replay of recordings at nominal and calibrated parameters")
    va.add_argument("files", nargs="+")
    va.add_argument("--figures", default=None, help="directory for sim_validation.png")
    va.add_argument("--json", default=None)
    va.set_defaults(func=cmd_validate)
    sim.set_defaults(func=lambda a: sim.print_help() or 2)

    b = bench.add_parser("sim", help="simulate the paper's training set size (1000 x 5 s) and time it")
    b.add_argument("--n", type=int, default=1000)
    b.add_argument("--duration", type=float, default=5.0)
    b.add_argument("--workers", type=int, default=None)
    b.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here (default stdout)")
    b.set_defaults(func=cmd_bench)


def cmd_run(args):
    from bldc_core.cli import parse_assignments
    from bldc_core.params import params_from_mapping
    from bldc_core.recording import write_csv

    from .effects import effects_from_mapping
    from .profiles import make_profile
    from .simulate import simulate

    params = params_from_mapping(parse_assignments(args.param))
    eff = effects_from_mapping(parse_assignments(args.effect, "effect"))
    rng = np.random.default_rng(args.seed)
    ref = make_profile(args.profile, 1, rng, args.duration, args.high_speed, args.ref_file)
    t0 = time.time()
    res = simulate(params, ref, eff, seed=args.seed, log_1khz=args.rate == "1000")
    rec = res.recording(0, "100hz" if args.rate == "100" else "1khz", name="sim")
    write_csv(rec, args.out)
    w, r = rec["omega"], rec["r"]
    print(json.dumps({"out": args.out, "samples": len(rec), "duration_s": round(float(rec["t"][-1]), 3),
                      "wall_s": round(time.time() - t0, 3), "omega_max_rpm": round(float(w.max()), 1),
                      "tracking_rmse_rpm": round(float(np.sqrt(np.mean((w - r) ** 2))), 2),
                      "effects": eff.active()}))
    return 0


def cmd_validate(args):
    from .replay import validate

    res = validate(args.files, args.figures)
    emit_json(res, args.json)
    return 0


def cmd_dataset(args):
    from .dataset import DatasetSpec, write_dataset

    if args.n <= 0 or args.duration <= 0:
        raise ValueError("--n and --duration must be > 0")
    spec = DatasetSpec(n=args.n, duration_s=args.duration, seed=args.seed, high_speed=args.high_speed,
                       profile=args.profile, shard_size=args.shard_size, effects=args.effects)
    info = write_dataset(spec, args.out, args.workers)
    print(json.dumps({"out": args.out, "shards": len(info["shards"]), "wall_s": info["wall_s"]}))
    return 0


def cmd_bench(args):
    from .dataset import DatasetSpec, generate

    spec = DatasetSpec(n=args.n, duration_s=args.duration, seed=12345)
    t0 = time.time()
    count = sum(a["ia"].shape[0] for _, a in generate(spec, args.workers))
    wall = time.time() - t0
    inner_steps = count * args.duration / 1e-4
    out = {"bench": "sim", "trajectories": count, "duration_s": args.duration, "inner_rate_hz": 10000,
           "log_rate_hz": 100, "wall_s": round(wall, 3), "motor_steps_per_s": round(inner_steps / wall),
           "real_time_ratio": round(count * args.duration / wall, 1), "bar_wall_s": 30.0, "pass": wall <= 30.0}
    emit_json(out, args.json)
    return 0 if out["pass"] else 1


if __name__ == "__main__":
    sys.exit(0)
