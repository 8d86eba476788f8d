"""`bldc record | replay | bag info|recover|check | import | up | demo` and `bldc bench pipeline|recorder`.

Importing this module registers the MCAP reader with bldc_core.recording (so `bldc eval` reads bags);
rclpy is imported only by the commands that run nodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .bag_recording import register as _register_reader

_register_reader()


def _ros_tail(args) -> list[str]:
    return list(args.ros_args or [])


def _p(name, value) -> list[str]:
    if isinstance(value, bool):
        value = "true" if value else "false"
    elif isinstance(value, (list, tuple)):
        value = "[" + ", ".join(str(v) for v in value) + "]"
    return ["-p", f"{name}:={value}"]


def register(sub, bench):
    rec = sub.add_parser("record", help="record the contract topics to an MCAP bag (the recorder node)")
    rec.add_argument("--out", help="bag file (default bags/bldc_<UTC time>.mcap)")
    rec.add_argument("--meta", action="append", metavar="KEY=VALUE", help="metadata, e.g. motor=..., load=inertia13")
    rec.add_argument("--topic", action="append", help="an extra topic to record")
    rec.add_argument("--duration", type=float, help="stop after this many seconds")
    rec.add_argument("--flush-interval", type=float, help="s between chunk flushes (default 0.2)")
    rec.add_argument("--chunk-size", type=int, help="bytes per chunk at most (default 1 MiB)")
    rec.add_argument("--compression", choices=("zstd", "lz4", "none"))
    rec.add_argument("--overwrite", action="store_true")
    rec.add_argument("--sim-time", action="store_true", help="log times from /clock (use_sim_time)")
    rec.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, help="any further ROS arguments")
    rec.set_defaults(func=cmd_record)

    rp = sub.add_parser("replay", help="republish a bag (with /clock) at real time, a rate factor or max speed")
    rp.add_argument("bag", help=".mcap file or rosbag2 directory")
    rp.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1 = real time)")
    rp.add_argument("--fast", action="store_true", help="as fast as possible (rate 0)")
    rp.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    rp.add_argument("--topics", nargs="+", help="only these topics (glob patterns)")
    rp.add_argument("--exclude", nargs="+", help="not these topics (glob), e.g. '/bldc/estimate/*'")
    rp.add_argument("--wait-for", type=int, default=0, metavar="N", help="start once /bldc/samples has N subscribers")
    rp.add_argument("--start", type=float, default=0.0, help="skip the first START seconds")
    rp.add_argument("--loop", action="store_true")
    rp.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER)
    rp.set_defaults(func=cmd_replay)

    bag = sub.add_parser("bag", help="bag tools: info, recover, check")
    bs = bag.add_subparsers(dest="bag_command", metavar="ACTION")
    bi = bs.add_parser("info", help="topics, counts, rates, duration, metadata")
    bi.add_argument("bag")
    bi.add_argument("--json", action="store_true")
    bi.set_defaults(func=cmd_bag_info)
    br = bs.add_parser("recover", help="rebuild a closed bag from a truncated one (killed recorder, disk full)")
    br.add_argument("file")
    br.add_argument("--out", help="output (default <name>.recovered.mcap)")
    br.add_argument("--force", action="store_true", help="overwrite the output")
    br.set_defaults(func=cmd_bag_recover)
    bc = bs.add_parser("check", help="read every message with the independent rosbags reader")
    bc.add_argument("bag")
    bc.set_defaults(func=cmd_bag_check)
    bag.set_defaults(func=lambda a: bag.print_help() or 2)

    im = sub.add_parser("import", help="lab CSV recordings (100 Hz) -> bags on the contract topics")
    im.add_argument("files", nargs="+", help="CSV files in the lab format")
    g = im.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", help="output bag (one input file)")
    g.add_argument("--out-dir", help="directory for <name>.mcap per input")
    im.add_argument("--repeat", type=int, help="1 kHz copies per CSV row (default: CSV period / 1 ms = 10)")
    im.add_argument("--meta", action="append", metavar="KEY=VALUE")
    im.add_argument("--overwrite", action="store_true")
    im.set_defaults(func=cmd_import)

    up = sub.add_parser("up", help="start the stack as processes (like ros2 launch bldc_bringup sim|hw.launch.py)")
    which = up.add_mutually_exclusive_group(required=True)
    which.add_argument("--sim", action="store_true", help="simulated motor (config/sim.yaml)")
    which.add_argument("--hw", action="store_true", help="real drive via uart_bridge_node (config/hw.yaml)")
    up.add_argument("--record", metavar="BAG", help="also record to this MCAP file")
    up.add_argument("--params", help="parameter YAML instead of bldc_bringup's config/<sim|hw>.yaml")
    up.add_argument("--no-ekf", action="store_true")
    up.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    up.add_argument("--log-dir", help="node logs (default out/up/<time>/)")
    up.add_argument("--nice", type=int, default=0, help="nice value of the drive and estimator nodes (negative: higher "
                    "priority, needs root/CAP_SYS_NICE)")
    up.set_defaults(func=cmd_up)

    demo = sub.add_parser("demo", help="sim + transformer + EKF + recorder for the fixed profile, then the score table and report")
    demo.add_argument("--out", default="out/demo")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--duration", type=float, help="profile length in s (default: the fixed profile's 20 s)")
    demo.set_defaults(func=cmd_demo)

    bp = bench.add_parser("pipeline", help="sim node -> estimator nodes -> meter: loss and latency across processes")
    bp.add_argument("--duration", type=float, default=60.0)
    bp.add_argument("--estimators", default="icl,ekf")
    bp.add_argument("--profile", default="random_steps")
    bp.add_argument("--record", action="store_true", help="run the recorder too")
    bp.add_argument("--nice", type=int, default=0, help="nice value of the pipeline's processes (e.g. -5 on a lab PC "
                    "shared with other work; negative needs root)")
    bp.add_argument("--workdir", help="logs (default out/bench_pipeline)")
    bp.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here (default stdout)")
    bp.set_defaults(func=lambda a: _bench("cmd_pipeline", a))
    brc = bench.add_parser("recorder", help="1 kHz + 2x100 Hz into the recorder: loss, memory; --kill-after: SIGKILL + recovery")
    brc.add_argument("--duration", type=float, default=600.0)
    brc.add_argument("--kill-after", type=float, help="SIGKILL the recorder after this many seconds, then recover")
    brc.add_argument("--flush-interval", type=float, default=0.2)
    brc.add_argument("--workdir", help="default out/bench_recorder")
    brc.add_argument("--json", nargs="?", const="-", default="-")
    brc.set_defaults(func=lambda a: _bench("cmd_recorder", a))


def _bench(name, args):
    from . import bench as b

    return getattr(b, name)(args)


def _assign(items) -> list[str]:
    out = []
    for it in items or []:
        if "=" not in it:
            raise ValueError(f"{it!r} must look like KEY=VALUE")
        out.append(it)
    return out


def cmd_record(args):
    from .recorder import main

    p = []
    if args.out:
        p += _p("output", args.out)
    if args.meta:
        p += _p("metadata", _assign(args.meta))
    if args.topic:
        p += _p("topics", args.topic)
    for name, v in (("max_duration_s", args.duration), ("flush_interval_s", args.flush_interval),
                    ("chunk_size", args.chunk_size), ("compression", args.compression)):
        if v is not None:
            p += _p(name, v)
    if args.overwrite:
        p += _p("overwrite", True)
    if args.sim_time:
        p += _p("use_sim_time", True)
    return main(["recorder", "--ros-args", *p, *_ros_tail(args)])


def cmd_replay(args):
    from .replay import main

    if not Path(args.bag).exists():
        raise FileNotFoundError(f"{args.bag}: no such bag")
    p = _p("bag", args.bag) + _p("rate", 0.0 if args.fast else float(args.rate))
    if args.no_clock:
        p += _p("clock", False)
    if args.topics:
        p += _p("topics", args.topics)
    if args.exclude:
        p += _p("exclude", args.exclude)
    if args.wait_for:
        p += _p("wait_for_subscribers", args.wait_for)
    if args.start:
        p += _p("start_offset_s", float(args.start))
    if args.loop:
        p += _p("loop", True)
    return main(["replay", "--ros-args", *p, *_ros_tail(args)])


def cmd_bag_info(args):
    from .bag import BagError, info

    try:
        i = info(args.bag)
    except BagError as exc:
        raise ValueError(str(exc)) from None
    if args.json:
        print(json.dumps(i, indent=2))
        return 0
    print(f"bag       {i['path']} ({i['size_bytes'] / 1e6:.2f} MB, {len(i['files'])} file(s))")
    print(f"duration  {i['duration_s']:.3f} s, {i['messages']} messages")
    w = max([len(t) for t in i["topics"]] + [5])
    for t, e in i["topics"].items():
        rate = f"{e['rate_hz']:9.2f} Hz" if e["rate_hz"] else ""
        print(f"  {t.ljust(w)}  {e['count']:>9}  {rate}  {e['type']}")
    for name, kv in i["metadata"].items():
        print(f"metadata  {name}: " + ", ".join(f"{k}={v if len(v) < 80 else v[:77] + '...'}" for k, v in kv.items()))
    return 0


def cmd_bag_recover(args):
    from .bag import BagError, recover

    try:
        r = recover(args.file, args.out, overwrite=args.force)
    except BagError as exc:
        raise ValueError(str(exc)) from None
    print(json.dumps(r, indent=2))
    return 0


def cmd_bag_check(args):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    counts = {}
    with AnyReader([Path(args.bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for con, _, raw in r.messages():
            r.deserialize(raw, con.msgtype)
            counts[con.topic] = counts.get(con.topic, 0) + 1
    print(json.dumps({"bag": args.bag, "reader": "rosbags", "messages": sum(counts.values()), "topics": counts}, indent=2))
    return 0


def cmd_import(args):
    from .bag_recording import import_csv

    meta = dict(kv.split("=", 1) for kv in _assign(args.meta))
    if args.out and len(args.files) != 1:
        raise ValueError("--out takes one input file; use --out-dir for several")
    results = []
    for f in args.files:
        out = Path(args.out) if args.out else Path(args.out_dir) / (Path(f).stem + ".mcap")
        results.append(import_csv(f, out, repeat=args.repeat, overwrite=args.overwrite, extra_meta=meta))
    print(json.dumps(results if len(results) > 1 else results[0], indent=2))
    return 0


def cmd_up(args):
    from .launcher import cmd_up as run

    return run(args)


def cmd_demo(args):
    from .demo import cmd_demo as run

    return run(args)


if __name__ == "__main__":
    sys.exit(0)
