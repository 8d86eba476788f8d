"""`bldc sim node` (run the sim node from a pip-only venv) and `bldc bench sim-node` (1 kHz delivery).

The bench starts a counting subscriber and the sim node as two separate processes, on a private
ROS_DOMAIN_ID restricted to localhost, streams `--duration` s in real time and reports samples sent
vs received, late (latency above --late-ms) and missing, latency and inter-arrival statistics and
the CPU of each process. Bar: late + missing <= 0.1 %. This module imports no rclpy at import time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time

BAR_PCT = 0.1


def register(simsub, bench):
    node = simsub.add_parser("node", help="run the ROS 2 sim node (same as `ros2 run bldc_sim_node sim_node`)")
    node.add_argument("--profile", help="fixed | random_steps | training | file | none (default fixed)")
    node.add_argument("--seed", type=int)
    node.add_argument("--duration", type=float, help="profile lap length in s")
    node.add_argument("--on-end", choices=("loop", "stop", "hold"))
    node.add_argument("--fast", action="store_true", help="as fast as possible, publishing /clock")
    node.add_argument("--param", action="append", metavar="SECTION.FIELD=VALUE", help="e.g. motor.rs_ohm=0.3")
    node.add_argument("--effect", action="append", metavar="FIELD=VALUE", help="e.g. dead_time_v=0.5")
    node.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, metavar="ARG",
                      help="the rest are ROS arguments, e.g. --ros-args -p name:=value ...")
    node.set_defaults(func=cmd_node)

    b = bench.add_parser("sim-node", help="sim node -> subscriber in another process: loss, lateness, CPU")
    b.add_argument("--duration", type=float, default=60.0, help="seconds streamed in real time")
    b.add_argument("--qos", default="reliable", help="reliable | sensor_data | best_effort_deep")
    b.add_argument("--late-ms", type=float, default=50.0, help="a sample received later than this after its stamp is late")
    b.add_argument("--profile", default="random_steps")
    b.add_argument("--stall", choices=("node", "subscriber"), help="freeze this process (SIGSTOP) now and then, "
                   "to test the QoS against machine stalls")
    b.add_argument("--stall-ms", type=float, default=200.0)
    b.add_argument("--stall-every", type=float, default=5.0, help="seconds between stalls")
    b.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here (default stdout)")
    b.set_defaults(func=cmd_bench)


def node_ros_args(args) -> list[str]:
    from bldc_core.cli import parse_assignments

    p = []
    for k, v in (("profile", args.profile), ("seed", args.seed), ("duration_s", args.duration),
                 ("on_end", args.on_end)):
        if v is not None:
            p += ["-p", f"{k}:={v}"]
    if args.fast:
        p += ["-p", "realtime:=false"]
    p += [x for k, v in parse_assignments(args.param).items() for x in ("-p", f"{k}:={v}")]
    p += [x for k, v in parse_assignments(args.effect, "effect").items() for x in ("-p", f"effects.{k}:={v}")]
    extra = list(args.ros_args or [])
    return ["--ros-args", *p, *extra] if (p or extra) else []


def cmd_node(args):
    from .node import main

    return main(["sim_node", *node_ros_args(args)])


# --- the bench -----------------------------------------------------------------------------------

def bench_env() -> dict:
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(40 + os.getpid() % 50))  # keep off other runs on this machine
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


SUMMARY = re.compile(r"sent (\d+) samples; max lag ([\d.]+) ms; dropped after stalls (\d+); "
                     r"streamed ([\d.]+) s, cpu ([\d.]+) s")


def parse_summary(log: str):
    """The sim node's closing line (SimNode.summary) as a regex match: sent, max lag, dropped, streamed, cpu."""
    return SUMMARY.search(log)


def _wait_rusage(proc, timeout_s, stall=None):
    """Reap a child with os.wait4 to get its own CPU times; kill it after timeout_s.
    stall = (pid, stall_s, every_s): SIGSTOP/SIGCONT that process meanwhile."""
    deadline = time.monotonic() + timeout_s
    next_stall = time.monotonic() + (stall[2] if stall else 1e9)
    while time.monotonic() < deadline:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return ru
        if time.monotonic() >= next_stall:
            os.kill(stall[0], signal.SIGSTOP)
            time.sleep(stall[1])
            os.kill(stall[0], signal.SIGCONT)
            next_stall += stall[2]
        time.sleep(0.05)
    proc.kill()
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return ru


def cmd_bench(args):
    if args.duration <= 0:
        raise ValueError("--duration must be > 0 s")
    env = bench_env()
    n_expect = int(round(args.duration * 1000))
    t_start = time.monotonic()
    sub = subprocess.Popen([sys.executable, "-m", "bldc_sim_node.bench", "count", "--expect", str(n_expect),
                            "--qos", args.qos, "--late-ms", str(args.late_ms)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    if sub.stdout.readline().strip() != "ready":
        sub.kill()
        raise RuntimeError(f"counting subscriber failed to start: {sub.stderr.read()[-2000:]}")
    t_node = time.monotonic()
    node = subprocess.Popen([sys.executable, "-m", "bldc_sim_node.node", "--ros-args", "-p", f"profile:={args.profile}",
                             "-p", f"duration_s:={args.duration}", "-p", "on_end:=stop", "-p", f"qos:={args.qos}",
                             "-p", "wait_for_subscribers:=1", "-p", "seed:=1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    stall = None
    if args.stall:
        stall = ((node if args.stall == "node" else sub).pid, args.stall_ms / 1e3, args.stall_every)
    node_ru = _wait_rusage(node, args.duration + 60, stall)
    node_wall = time.monotonic() - t_node
    node_log = node.stdout.read()
    sub_ru = _wait_rusage(sub, 15)
    sub_wall = time.monotonic() - t_start
    try:
        counted = json.loads(sub.stdout.read().strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise RuntimeError(f"counting subscriber gave no result: {sub.stderr.read()[-2000:]}") from None
    m = parse_summary(node_log)
    if node.returncode != 0 or not m:
        raise RuntimeError(f"sim node failed (rc {node.returncode}): {node_log[-2000:]}")
    sent, stream_s, stream_cpu = int(m.group(1)), float(m.group(4)), float(m.group(5))
    unique = counted["unique"]
    missing = sent - unique
    late = counted["late"]
    bad_pct = 100.0 * (missing + late) / max(1, sent)
    out = {
        "bench": "sim-node", "duration_s": args.duration, "qos": args.qos, "rate_hz": 1000,
        "sent": sent, "received": counted["received"], "unique": unique, "missing": missing,
        "missing_pct": round(100.0 * missing / max(1, sent), 4), "late": late, "late_ms": args.late_ms,
        "late_pct": round(100.0 * late / max(1, sent), 4), "out_of_order": counted["out_of_order"],
        "dropped_after_stalls": int(m.group(3)), "publisher_max_lag_ms": float(m.group(2)),
        "latency_ms": counted["latency_ms"], "inter_arrival_ms": counted["inter_arrival_ms"],
        "cpu_pct": {"node": round(100.0 * stream_cpu / max(stream_s, 1e-9), 1),
                    "subscriber": counted["cpu_pct"],
                    "node_process_incl_startup": round(100.0 * (node_ru.ru_utime + node_ru.ru_stime) / node_wall, 1),
                    "subscriber_process_incl_startup": round(100.0 * (sub_ru.ru_utime + sub_ru.ru_stime) / sub_wall, 1)},
        "stall": f"{args.stall} {args.stall_ms:g} ms every {args.stall_every:g} s" if args.stall else None,
        "load_avg_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count(),
        "bar_late_or_missing_pct": BAR_PCT, "late_or_missing_pct": round(bad_pct, 4), "pass": bad_pct <= BAR_PCT,
    }
    from bldc_core.cli import emit_json

    emit_json(out, args.json)
    return 0 if out["pass"] else 1


def count_main(argv=None) -> int:
    """The counting subscriber (its own process): records receive time and stamp of every sample."""
    ap = argparse.ArgumentParser(prog="bldc_sim_node.bench count")
    ap.add_argument("--expect", type=int, required=True)
    ap.add_argument("--qos", default="reliable")
    ap.add_argument("--late-ms", type=float, default=50.0)
    ap.add_argument("--idle-s", type=float, default=3.0, help="stop this long after the last sample")
    a = ap.parse_args(argv)

    import numpy as np
    import rclpy
    from sensor_msgs.msg import JointState

    from bldc_core import rosqos, topics
    from bldc_core.estimator_node import make_executor

    cap = a.expect + 10000
    recv = np.zeros(cap, np.int64)
    stamp = np.zeros(cap, np.int64)
    st = {"n": 0, "cpu0": None, "last": None}

    def on_sample(msg):
        i = st["n"]
        if i < cap:
            recv[i] = time.time_ns()
            stamp[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if i == 0:
            st["cpu0"], st["t0"] = time.process_time(), time.monotonic()
        st["n"] = i + 1
        st["last"] = time.monotonic()
        st["cpu1"], st["t1"] = time.process_time(), st["last"]

    rclpy.init()
    node = rclpy.create_node("bench_counter")
    node.create_subscription(JointState, topics.SAMPLES, on_sample, rosqos.samples_qos(a.qos))
    ex = make_executor()
    ex.add_node(node)
    print("ready", flush=True)
    deadline = time.monotonic() + a.expect / 1000.0 + 120
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.2)
        if st["n"] >= a.expect or (st["last"] and time.monotonic() - st["last"] > a.idle_s):
            break
    n = min(st["n"], cap)
    r, s = recv[:n], stamp[:n]
    lat = (r - s) / 1e6
    ia = np.diff(r) / 1e6
    q = (lambda x, p: round(float(np.percentile(x, p)), 3) if x.size else None)
    res = {"received": st["n"], "unique": int(np.unique(s).size), "out_of_order": int(np.sum(np.diff(s) <= 0)),
           "late": int(np.sum(lat > a.late_ms)),
           "latency_ms": {"p50": q(lat, 50), "p99": q(lat, 99), "p999": q(lat, 99.9), "max": q(lat, 100)},
           "inter_arrival_ms": {"mean": round(float(ia.mean()), 4) if ia.size else None, "p50": q(ia, 50),
                                "p99": q(ia, 99), "max": q(ia, 100), "gaps_over_10ms": int(np.sum(ia > 10))},
           "cpu_pct": round(100 * (st["cpu1"] - st["cpu0"]) / max(st["t1"] - st["t0"], 1e-9), 1) if n > 1 else None}
    print(json.dumps(res), flush=True)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["count"]:
        sys.exit(count_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} count --expect N")
