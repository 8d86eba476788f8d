"""`bldc bench pipeline` and `bldc bench recorder` (JSON, like `bldc bench sim-node`).

pipeline: sim node -> transformer node (+ EKF node) -> a meter, each in its own process, on a private
ROS_DOMAIN_ID restricted to localhost (+ the recorder with --record). The meter stamps the receipt of
every sample and estimate (time.time_ns); estimates carry their sample's stamp (the sim node's wall
clock schedule, t0 + k ms), so `latency_ms` = estimate receipt - sample stamp (what a consumer sees,
including the sim node's own publishing lag), `estimator_latency_ms` = estimate receipt - receipt of
that sample at the meter (the estimator node alone), `sample_latency_ms` = sample receipt - stamp.
The estimator nodes run with `publish_invalid:=true`, so a step the estimator itself declares invalid
(warm-up, an EKF reset) still arrives (NaN speed) and is counted as `invalid`, apart from `missing`
(never arrived: lost or late). Bars: samples and estimates missing <= 0.1 %, p99 latency <= 5 ms.

recorder: a light synthetic source (1 kHz JointState with catch-up pacing + two 100 Hz estimate
topics) -> the recorder; counts what the bag holds (read back with rosbags) against what was sent, and
the recorder's memory (VmRSS) and CPU. `--kill-after S` SIGKILLs the recorder after S s, runs
`bag.recover` and checks that >= 99 % of the messages sent before the kill are in the recovered bag.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bldc_core.cli import emit_json

LOSS_BAR_PCT = 0.1
P99_BAR_MS = 5.0
RECOVER_BAR_PCT = 99.0


def bench_env() -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = env.get("BLDC_BENCH_DOMAIN", str(100 + os.getpid() % 100))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _q(x, p):
    return round(float(np.percentile(x, p)), 3) if len(x) else None


def _stats(ms) -> dict:
    ms = np.asarray(ms, float)
    return {"n": int(ms.size), "p50": _q(ms, 50), "p90": _q(ms, 90), "p99": _q(ms, 99), "p999": _q(ms, 99.9),
            "max": _q(ms, 100)}


def _wait_rusage(proc, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return ru
        time.sleep(0.05)
    proc.kill()
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return ru


def _niced(nice: int):
    """preexec_fn giving a child (and every thread it starts) this nice value; negative needs root/CAP_SYS_NICE."""
    if not nice:
        return None

    def fn():
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    return fn


def _cpu_pct(ru, wall):
    return round(100.0 * (ru.ru_utime + ru.ru_stime) / max(wall, 1e-9), 1)


# --- pipeline ------------------------------------------------------------------------------------

def cmd_pipeline(args) -> int:
    from .launcher import ESTIMATORS, RECORDER, command, installed

    if args.duration <= 0:
        raise ValueError("--duration must be > 0 s")
    wanted = [n.strip() for n in args.estimators.split(",") if n.strip()]
    node_of = {"icl": "icl_estimator_node", "ekf": "ekf_node"}
    specs = []
    for n in wanted:
        if n not in node_of:
            raise ValueError(f"unknown estimator {n!r}; choose icl, ekf")
        spec = next(s for s in ESTIMATORS if s.name == node_of[n])
        if installed(spec):
            specs.append((n, spec))
        else:
            print(f"note: {spec.name} not installed, benchmarking without it", file=sys.stderr)
    env = bench_env()
    tmp = Path(args.workdir or "out/bench_pipeline")
    tmp.mkdir(parents=True, exist_ok=True)
    pre = _niced(args.nice)
    meter = subprocess.Popen([sys.executable, "-m", "bldc_tools.bench", "meter", "--estimators", ",".join(n for n, _ in specs),
                              "--expect", str(int(args.duration * 1000))],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=pre)
    if meter.stdout.readline().strip() != "ready":
        meter.kill()
        raise RuntimeError(f"meter failed to start: {meter.stderr.read()[-2000:]}")
    procs = {}
    for n, spec in specs:
        procs[spec.name] = subprocess.Popen(command(spec) + ["--ros-args", "-p", "publish_invalid:=true"],
                                            stdout=open(tmp / f"{spec.name}.log", "w"),
                                            stderr=subprocess.STDOUT, env=env, preexec_fn=pre)
    if args.record:
        bag = tmp / "pipeline.mcap"
        procs["recorder"] = subprocess.Popen(command(RECORDER) + ["--ros-args", "-p", f"output:={bag}", "-p", "overwrite:=true"],
                                             stdout=open(tmp / "recorder.log", "w"), stderr=subprocess.STDOUT, env=env, preexec_fn=pre)
    # start the drive once the consumers are up and idle (model loaded), as `bldc up` does
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not all(
            (tmp / f"{spec.name}.log").exists() and "/bldc/samples ->" in (tmp / f"{spec.name}.log").read_text()
            for _, spec in specs):
        if any(p.poll() is not None for p in procs.values()):
            raise RuntimeError(f"a node exited early; logs in {tmp}")
        time.sleep(0.2)
    time.sleep(1.0)
    t_sim = time.monotonic()
    n_subs = 1 + len(specs) + (1 if args.record else 0)
    sim = subprocess.Popen([sys.executable, "-m", "bldc_sim_node.node", "--ros-args", "-p", f"profile:={args.profile}",
                            "-p", f"duration_s:={args.duration}", "-p", "on_end:=stop", "-p", f"wait_for_subscribers:={n_subs}",
                            "-p", "seed:=1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                           preexec_fn=pre)
    sim_ru = _wait_rusage(sim, args.duration + 120)
    sim_wall = time.monotonic() - t_sim
    sim_log = sim.stdout.read()
    time.sleep(1.0)
    ru = {}
    for name, p in procs.items():
        p.send_signal(signal.SIGINT)
    for name, p in procs.items():
        ru[name] = _wait_rusage(p, 15)
    meter_ru = _wait_rusage(meter, 20)
    try:
        m = json.loads(meter.stdout.read().strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        raise RuntimeError(f"meter gave no result: {meter.stderr.read()[-2000:]}") from None
    from bldc_sim_node.bench import parse_summary

    mm = parse_summary(sim_log)
    if sim.returncode != 0 or not mm:
        raise RuntimeError(f"sim node failed (rc {sim.returncode}): {sim_log[-2000:]}")
    sent = int(mm.group(1))
    stream_s = float(mm.group(4))
    s_missing = sent - m["samples"]["unique"]
    out = {"bench": "pipeline", "duration_s": args.duration, "profile": args.profile, "nice": args.nice,
           "estimators": [n for n, _ in specs], "recorder": bool(args.record),
           "samples": {"sent": sent, **m["samples"], "missing": s_missing,
                       "missing_pct": round(100.0 * s_missing / max(1, sent), 4)},
           "sim_node": {"max_lag_ms": float(mm.group(2)), "dropped_after_stalls": int(mm.group(3)),
                        "cpu_pct": round(100.0 * float(mm.group(5)) / max(stream_s, 1e-9), 1)},
           "estimates": m["estimates"],
           "cpu_pct_incl_startup": {"sim_node": _cpu_pct(sim_ru, sim_wall), **{k: _cpu_pct(v, sim_wall) for k, v in ru.items()},
                                    "meter": m.get("cpu_pct")},
           "load_avg_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}
    worst_loss = max([out["samples"]["missing_pct"]] + [e["missing_pct"] for e in m["estimates"].values()])
    worst_p99 = max([e["latency_ms"]["p99"] or 0.0 for e in m["estimates"].values()] + [0.0])
    out["bars"] = {"missing_pct_max": LOSS_BAR_PCT, "p99_latency_ms_max": P99_BAR_MS}
    out["worst_missing_pct"] = worst_loss
    out["worst_p99_latency_ms"] = worst_p99
    out["pass"] = bool(worst_loss <= LOSS_BAR_PCT and worst_p99 <= P99_BAR_MS and m["estimates"])
    emit_json(out, args.json)
    return 0 if out["pass"] else 1


def meter_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bldc_tools.bench meter")
    ap.add_argument("--estimators", default="icl")
    ap.add_argument("--expect", type=int, required=True)
    ap.add_argument("--idle-s", type=float, default=3.0)
    a = ap.parse_args(argv)

    import rclpy
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from sensor_msgs.msg import JointState

    from bldc_core import rosqos, topics
    from bldc_core.estimator import Decimator
    from bldc_core.estimator_node import make_executor

    names = [n for n in a.estimators.split(",") if n]
    cap = a.expect + 20000
    s_recv = np.zeros(cap, np.int64)
    s_stamp = np.zeros(cap, np.int64)
    e = {n: {"recv": np.zeros(cap // 5, np.int64), "stamp": np.zeros(cap // 5, np.int64),
             "valid": np.zeros(cap // 5, bool), "n": 0} for n in names}
    st = {"n": 0, "last": None, "cpu0": None}

    import struct

    unpack = struct.Struct("<iI").unpack_from

    def on_sample(data):  # raw CDR: 4-byte encapsulation header, then header.stamp (int32 sec, uint32 nanosec)
        i = st["n"]
        if i < cap:
            s_recv[i] = time.time_ns()
            sec, nsec = unpack(data, 4)
            s_stamp[i] = sec * 1_000_000_000 + nsec
        if i == 0:
            st["cpu0"], st["t0"] = time.process_time(), time.monotonic()
        st["n"] = i + 1
        st["last"] = time.monotonic()
        st["cpu1"], st["t1"] = time.process_time(), st["last"]

    def on_est(msg, name):
        d = e[name]
        i = d["n"]
        if i < len(d["recv"]):
            d["recv"][i] = time.time_ns()
            d["stamp"][i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            d["valid"][i] = math.isfinite(msg.twist.twist.angular.z)
        d["n"] = i + 1
        st["last"] = time.monotonic()

    rclpy.init()
    node = rclpy.create_node("bench_meter")
    node.create_subscription(JointState, topics.SAMPLES, on_sample, rosqos.qos("samples"), raw=True)
    for n in names:
        node.create_subscription(TwistWithCovarianceStamped, topics.estimate_topic(n), lambda m, n=n: on_est(m, n),
                                 rosqos.qos("estimate"))
    ex = make_executor()
    ex.add_node(node)
    print("ready", flush=True)
    deadline = time.monotonic() + a.expect / 1000.0 + 180
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.2)
        if st["last"] and time.monotonic() - st["last"] > a.idle_s:
            break
    n = min(st["n"], cap)
    sr, ss = s_recv[:n], s_stamp[:n]
    order = np.argsort(ss, kind="stable")
    uniq, first = np.unique(ss[order], return_index=True)
    recv_of = sr[order][first]
    dec = Decimator(0.01)
    grid = np.array([t for t in uniq if dec.accept(t / 1e9)], np.int64)
    res = {"samples": {"received": st["n"], "unique": int(uniq.size), "out_of_order": int(np.sum(np.diff(ss) <= 0)),
                       "latency_ms": _stats((sr - ss) / 1e6)},
           "estimates": {},
           "cpu_pct": round(100 * (st["cpu1"] - st["cpu0"]) / max(st["t1"] - st["t0"], 1e-9), 1) if n > 1 else None}
    for name, d in e.items():
        k = min(d["n"], len(d["recv"]))
        rv, stp, val = d["recv"][:k], d["stamp"][:k], d["valid"][:k]
        if not k:
            res["estimates"][name] = {"received": 0, "missing": None, "missing_pct": 100.0,
                                      "latency_ms": _stats([]), "estimator_latency_ms": _stats([])}
            continue
        expected = grid[grid >= stp.min()]
        got = np.intersect1d(np.unique(stp), expected)
        missing = int(expected.size - got.size)
        pos = np.searchsorted(uniq, stp)
        ok = (pos < uniq.size) & (uniq[np.minimum(pos, uniq.size - 1)] == stp)
        res["estimates"][name] = {
            "received": int(d["n"]), "unique": int(np.unique(stp).size), "expected": int(expected.size),
            # declared invalid by the estimator (warm-up, resets): arrived, not lost
            "invalid": int((~val).sum()), "invalid_at_s": [round((t - uniq[0]) / 1e9, 3) for t in stp[~val][:12]],
            "missing": missing, "missing_pct": round(100.0 * missing / max(1, expected.size), 4),
            # where the gaps are (s after the first sample): at the ends = start-up/shutdown, inside = loss
            "missing_at_s": [round((t - uniq[0]) / 1e9, 3) for t in np.setdiff1d(expected, got)[:5]],
            "latency_ms": _stats((rv - stp) / 1e6),
            "estimator_latency_ms": _stats((rv[ok] - recv_of[pos[ok]]) / 1e6)}
    print(json.dumps(res), flush=True)
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# --- recorder ------------------------------------------------------------------------------------

def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cmd_recorder(args) -> int:
    from .launcher import RECORDER, command

    env = bench_env()
    work = Path(args.workdir or "out/bench_recorder")
    work.mkdir(parents=True, exist_ok=True)
    bag = work / "bench.mcap"
    for p in (bag, work / "bench.recovered.mcap"):
        p.unlink(missing_ok=True)
    sent_file = work / "sent.npz"
    rec_cmd = command(RECORDER) + ["--ros-args", "-p", f"output:={bag}", "-p", "overwrite:=true",
                                   "-p", f"flush_interval_s:={args.flush_interval}"]
    t_rec = time.monotonic()
    rec = subprocess.Popen(rec_cmd, stdout=open(work / "recorder.log", "w"), stderr=subprocess.STDOUT, env=env)
    src = subprocess.Popen([sys.executable, "-m", "bldc_tools.bench", "source", "--duration", str(args.duration),
                            "--out", str(sent_file), "--subscribers", "1"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    rss = []
    kill_ns = None
    t_stream = None
    while src.poll() is None:
        time.sleep(0.5)
        if t_stream is None and (work / "bench.mcap").exists() and (work / "bench.mcap").stat().st_size > 4096:
            t_stream = time.monotonic()
        r = _rss_kb(rec.pid)
        if r is not None and rec.poll() is None:
            rss.append((round(time.monotonic() - t_rec, 1), r))
        if args.kill_after and t_stream is not None and kill_ns is None and time.monotonic() - t_stream >= args.kill_after:
            kill_ns = time.time_ns()
            os.kill(rec.pid, signal.SIGKILL)
            time.sleep(0.5)
            src.send_signal(signal.SIGINT)
    src_out = src.stdout.read()
    if kill_ns is None:
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
    rec_ru = _wait_rusage(rec, 30)
    rec_wall = time.monotonic() - t_rec
    if not sent_file.exists():
        raise RuntimeError(f"source failed: {src_out[-2000:]}")
    sent = np.load(sent_file)
    out = {"bench": "recorder", "duration_s": args.duration, "flush_interval_s": args.flush_interval,
           "recorder_rc": rec.returncode, "recorder_cpu_pct_incl_startup": _cpu_pct(rec_ru, rec_wall),
           "bag_bytes": bag.stat().st_size if bag.exists() else 0}
    if rss:
        vals = np.array([r for _, r in rss])
        n10 = max(1, len(vals) // 10)
        out["rss_mb"] = {"first_10pct_max": round(vals[:n10].max() / 1024, 1), "last_10pct_max": round(vals[-n10:].max() / 1024, 1),
                         "max": round(vals.max() / 1024, 1), "samples": len(vals)}
    topics_sent = {str(k): sent[k] for k in sent.files}
    if kill_ns is not None:
        from .bag import recover

        t = time.monotonic()
        rep = recover(bag, work / "bench.recovered.mcap", overwrite=True)
        out["recover"] = {k: rep[k] for k in ("messages", "dropped_bytes", "stopped_at")}
        out["recover"]["seconds"] = round(time.monotonic() - t, 2)
        read = _rosbags_count(work / "bench.recovered.mcap")
        out["kill_after_s"] = args.kill_after
        per = {}
        tot_sent = tot_got = 0
        for key, arr in topics_sent.items():
            topic = key.replace("__", "/")
            before = arr[:, 1] < kill_ns  # send time before the kill
            stamps = set(arr[before, 0].tolist())
            got = len(stamps & read.get(topic, set()))
            per[topic] = {"sent_before_kill": int(before.sum()), "in_recovered_bag": got}
            tot_sent += int(before.sum())
            tot_got += got
        out["topics"] = per
        out["sent_before_kill"] = tot_sent
        out["recovered"] = tot_got
        out["recovered_pct"] = round(100.0 * tot_got / max(1, tot_sent), 3)
        out["bar_recovered_pct_min"] = RECOVER_BAR_PCT
        out["pass"] = out["recovered_pct"] >= RECOVER_BAR_PCT
    else:
        read = _rosbags_count(bag)
        per = {}
        lost = 0
        for key, arr in topics_sent.items():
            topic = key.replace("__", "/")
            got = len(set(arr[:, 0].tolist()) & read.get(topic, set()))
            per[topic] = {"sent": int(len(arr)), "in_bag": got, "lost": int(len(arr) - got)}
            lost += len(arr) - got
        out["topics"] = per
        out["lost"] = int(lost)
        rss_ok = "rss_mb" not in out or out["rss_mb"]["last_10pct_max"] <= out["rss_mb"]["first_10pct_max"] + 50
        out["memory_bounded"] = bool(rss_ok)
        out["pass"] = bool(lost == 0 and rss_ok and rec.returncode == 0)
    out["load_avg_1min"] = round(os.getloadavg()[0], 2)
    out["cores"] = os.cpu_count()
    emit_json(out, args.json)
    return 0 if out["pass"] else 1


def _rosbags_count(path) -> dict:
    """{topic: set of header stamps (ns)} read with the independent rosbags reader."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, set] = {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = [c for c in r.connections if c.msgtype in ("sensor_msgs/msg/JointState",
                                                            "geometry_msgs/msg/TwistWithCovarianceStamped")]
        for con, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, con.msgtype)
            out.setdefault(con.topic, set()).add(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
    return out


def source_main(argv=None) -> int:
    """1 kHz samples (catch-up) + /bldc/estimate/{icl,ekf} at 100 Hz; saves (stamp, send time) per topic."""
    ap = argparse.ArgumentParser(prog="bldc_tools.bench source")
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--subscribers", type=int, default=1)
    a = ap.parse_args(argv)

    import rclpy
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from sensor_msgs.msg import JointState

    from bldc_core import msgconv, rosqos, topics
    from bldc_core.estimator import Estimate

    rclpy.init()
    node = rclpy.create_node("bench_source")
    ps = node.create_publisher(JointState, topics.SAMPLES, rosqos.qos("samples"))
    pe = {n: node.create_publisher(TwistWithCovarianceStamped, topics.estimate_topic(n), rosqos.qos("estimate"))
          for n in ("icl", "ekf")}
    t_wait = time.monotonic() + 60
    while time.monotonic() < t_wait and (ps.get_subscription_count() < a.subscribers
                                         or any(p.get_subscription_count() < a.subscribers for p in pe.values())):
        time.sleep(0.05)
    time.sleep(0.5)
    n = int(round(a.duration * 1000))
    log_s = np.zeros((n, 2), np.int64)
    log_e = {k: np.zeros((n // 10 + 1, 2), np.int64) for k in pe}
    ne = 0
    t0_ns = time.time_ns()
    start = time.monotonic()
    msg = None
    k = 0
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    try:
        while k < n and not stop["flag"]:
            due = start + k * 1e-3
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            stamp = t0_ns + k * 1_000_000
            msg = msgconv.values_to_msg(stamp, (0.1, 0.2, 0.3, 0.4, (k % 6283) * 1e-3, 10.0), "bench", msg)
            ps.publish(msg)
            log_s[k] = (stamp, time.time_ns())
            if k % 10 == 0:
                for name, p in pe.items():
                    em = msgconv.estimate_to_msg(Estimate(stamp / 1e9, 10.0, 0.5, name), stamp=msg.header.stamp)
                    p.publish(em)
                    log_e[name][ne] = (stamp, time.time_ns())
                ne += 1
            k += 1
    finally:
        if not stop["flag"]:
            from rclpy.duration import Duration

            for p in (ps, *pe.values()):
                p.wait_for_all_acked(Duration(seconds=2.0))
        np.savez(a.out, **{topics.SAMPLES.replace("/", "__"): log_s[:k]},
                 **{topics.estimate_topic(name).replace("/", "__"): arr[:ne] for name, arr in log_e.items()})
        node.destroy_node()
        rclpy.try_shutdown()
    print(json.dumps({"sent_samples": k, "sent_estimates": ne}), flush=True)
    return 0


if __name__ == "__main__":
    cmd = sys.argv[1:2]
    if cmd == ["meter"]:
        sys.exit(meter_main(sys.argv[2:]))
    if cmd == ["source"]:
        sys.exit(source_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} meter|source ...")
