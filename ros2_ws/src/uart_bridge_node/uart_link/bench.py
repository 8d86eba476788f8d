"""`bldc bench uart`: the bridge node against the board emulator, scenario by scenario.

Each scenario runs three (four) processes on a private ROS_DOMAIN_ID, localhost only: the board
emulator on a pty (recording every sample it sent: board counter, scheduled instant, raw values, and
whether the packet went out intact, corrupted, dropped, stalled or offline), the bridge node, and a
counting subscriber (recording every published sample and publishing speed-reference steps); the
'clean' scenario adds an estimator node downstream. Published samples are matched to sent ones by
their exact raw values (the SI conversion is invertible), so `published`, `in_order` and
`corrupt_published` are exact counts, not estimates. This module imports no rclpy at import time.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from .mcp import Scaling

BAR_PUBLISHED_PCT = 99.9


def scenarios(args) -> dict:
    fd = args.fault_duration
    return {
        "clean": {"duration": args.duration, "estimator": args.estimator != "none", "emu": []},
        "corrupt_1pct_disconnect_2s": {"duration": fd, "emu": ["--corrupt-rate", "0.01", "--disconnect", f"{fd * 0.4:g}:2"]},
        "garbage": {"duration": min(fd, 10.0), "emu": ["--garbage-rate", "0.05"]},
        "dropped_1pct": {"duration": min(fd, 10.0), "emu": ["--drop-rate", "0.01"]},
        "stall": {"duration": min(fd, 10.0), "emu": ["--stall", "4:1"]},  # > the 0.5 s watchdog
        "board_fault": {"duration": min(fd, 10.0), "emu": ["--fault", "4:0.02"]},
    }


def bench_env() -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(env.get("BLDC_BENCH_DOMAIN", 60 + os.getpid() % 40))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _readline(proc, want, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(want):
            return line
    return None


def _stop(proc, sig=signal.SIGINT, timeout=10.0):
    if proc is None or proc.poll() is not None:
        return proc.returncode if proc else None
    proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def run_scenario(name, spec, work, env) -> dict:
    link = os.path.join(work, "board")
    emu_rec, sub_rec, bridge_stats = (os.path.join(work, f) for f in ("emu.npz", "sub.npz", "bridge.json"))
    py = sys.executable
    procs = {}
    try:
        procs["sub"] = subprocess.Popen([py, "-m", "uart_link.bench", "count", "--out", sub_rec],
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        if not _readline(procs["sub"], "ready", 30):
            raise RuntimeError("counting subscriber did not start")
        procs["emu"] = subprocess.Popen([py, "-m", "bldc_core.cli", "board-emulator", "--pty", "--link", link,
                                         "--record", emu_rec, "--seed", "1", *spec["emu"]],
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        if not _readline(procs["emu"], "ready", 30):
            raise RuntimeError("board emulator did not start")
        n_subs = 1
        if spec.get("estimator"):
            procs["est"] = subprocess.Popen([py, "-m", "ekf_node.node"], stdout=subprocess.DEVNULL,
                                            stderr=subprocess.STDOUT, env=env)
            n_subs = 2
        t_bridge = time.time()
        procs["bridge"] = subprocess.Popen(
            [py, "-m", "uart_bridge_node.node", "--ros-args", "-p", f"port:={link}", "-p", "autostart:=true",
             "-p", f"stats_file:={bridge_stats}", "-p", f"wait_for_subscribers:={n_subs}"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        # stream for `duration` s once the bridge reports streaming (its log line)
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(procs["bridge"].stdout), daemon=True)
        reader.start()
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end and not any("streaming" in x for x in lines):
            if procs["bridge"].poll() is not None:
                break
            time.sleep(0.1)
        cpu0 = {k: _cpu_s(p.pid) for k, p in procs.items()}
        t_cpu = time.monotonic()
        time.sleep(spec["duration"])
        cpu = {k: round(100.0 * (_cpu_s(p.pid) - cpu0[k]) / (time.monotonic() - t_cpu), 1) for k, p in procs.items()}
        est_alive = procs["est"].poll() is None if "est" in procs else None
        bridge_alive = procs["bridge"].poll() is None
        rc_bridge = _stop(procs["bridge"])
        reader.join(5)
        bridge_log = "".join(lines)
        _stop(procs["emu"], signal.SIGTERM)
        _stop(procs.get("est"))
        _stop(procs["sub"])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    if not os.path.exists(bridge_stats):
        raise RuntimeError(f"bridge wrote no stats (rc {rc_bridge}): {bridge_log[-3000:]}")
    out = analyse(name, emu_rec, sub_rec, bridge_stats)
    out.update(bridge_alive_at_end=bridge_alive, bridge_rc=rc_bridge, bridge_started_wall=t_bridge,
               cpu_pct_of_one_core={{"sub": "subscriber", "emu": "emulator", "est": "estimator"}.get(k, k): v
                                    for k, v in cpu.items()})
    if est_alive is not None:
        out["estimator"] = {"alive_at_end": est_alive, **out.pop("_estimates")}
    else:
        out.pop("_estimates")
    return out


def _cpu_s(pid) -> float:
    """CPU seconds (user + system) of a running process, from /proc (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _raw_of(values: np.ndarray, sc: Scaling) -> np.ndarray:
    """Published SI values -> the board's int16 values (exact inverse of Scaling.to_si)."""
    q = np.empty(values.shape, dtype=np.int64)
    q[:, 0:2] = np.rint(values[:, 0:2] / sc.voltage_v_per_lsb)
    q[:, 2:4] = np.rint(values[:, 2:4] / sc.current_a_per_lsb)
    a = np.rint(values[:, 4] * 65536.0 / (2 * math.pi)).astype(np.int64) & 0xFFFF
    q[:, 4] = np.where(a >= 32768, a - 65536, a)
    q[:, 5] = np.rint(values[:, 5] / (sc.speed_unit_hz * 2 * math.pi))
    return q.astype(np.int16)


def _greedy(sent_raw, pub_keys):
    where = {}
    for i, row in enumerate(sent_raw):
        where.setdefault(row.tobytes(), []).append(i)
    out = np.empty(len(pub_keys), dtype=np.int64)
    ptr = -1
    for j, key in enumerate(pub_keys):
        idx = where.get(key)
        if not idx:
            out[j] = -1
            continue
        k = bisect.bisect_right(idx, ptr)
        if k >= len(idx):
            out[j] = -2
            continue
        ptr = out[j] = idx[k]
    return out


def match(sent_raw: np.ndarray, pub_raw: np.ndarray, intact=None):
    """In-order matching of published rows to the *intact* sent rows by exact value: each published row
    takes the first equal intact row after the previous match (the subsequence test, so equal values of
    a motor at rest never cause a false miss). Returns the index into sent, -1 for a row equal to no
    sent row, -2 for one equal only to intact rows at or before the previous match (out of order), -3
    for one equal only to rows of damaged / unsent packets (a corrupted sample got through)."""
    intact = np.ones(sent_raw.shape[0], bool) if intact is None else np.asarray(intact, bool)
    keys = [row.tobytes() for row in pub_raw]
    ii = np.flatnonzero(intact)
    m = _greedy(sent_raw[ii], keys)
    out = np.where(m >= 0, ii[np.maximum(m, 0)], m)
    bad = {row.tobytes() for row in sent_raw[~intact]}
    for j in np.flatnonzero(out == -1):
        if keys[j] in bad:
            out[j] = -3
    return out


def _events(evts, what):
    return [e for e in evts if e[1] == what or (e[1] == "cmd" and e[2] == what)]


def analyse(name, emu_rec, sub_rec, bridge_stats) -> dict:
    emu = np.load(emu_rec)
    with open(os.path.splitext(emu_rec)[0] + ".json") as f:
        emu_j = json.load(f)
    sub = np.load(sub_rec)
    with open(bridge_stats) as f:
        br = json.load(f)
    st = br["stats"]
    status, raw, tick, due = emu["status"], emu["raw"], emu["tick"], emu["due_ns"]
    transmitted = np.isin(status, (0, 1, 2))  # intact, corrupted, dropped on the wire
    pos, stamps, recv = sub["positions"], sub["stamps"], sub["recv_ns"]
    m = match(raw, _raw_of(pos, Scaling()), status == 0)
    corrupt = int(np.sum((m == -1) | (m == -3)))
    out_of_order = int(np.sum(m == -2))
    mono = bool(np.all(np.diff(stamps) > 0)) if stamps.size > 1 else True
    good = m >= 0
    ticks_pub = tick[m[good]]
    span = int((ticks_pub[-1] - ticks_pub[0]) // 10 + 1) if ticks_pub.size else 0
    err_ms = (stamps[good] - due[m[good]]) / 1e6
    med = float(np.median(err_ms)) if err_ms.size else float("nan")
    dev = np.abs(err_ms - med)
    q = (lambda x, p: round(float(np.percentile(x, p)), 3) if x.size else None)
    late_ms = (emu["gen_ns"][m[good]] - due[m[good]]) / 1e6  # the emulator computed the sample this late
    on_time = late_ms < 2.0
    res = {
        "scenario": name,
        "sent": int(transmitted.sum()),
        "sent_intact": int(np.sum(status == 0)),
        "published": int(pos.shape[0]),
        "published_pct": round(100.0 * good.sum() / max(1, transmitted.sum()), 4),
        "published_pct_of_intact": round(100.0 * good.sum() / max(1, np.sum(status == 0)), 4),
        "in_order": out_of_order == 0 and mono,
        "out_of_order": out_of_order,
        "stamps_monotonic": mono,
        "corrupt_published": corrupt,
        "errors_injected": {k: v for k, v in emu_j["injected"].items() if v},
        "errors_counted": {k: st[k] for k in ("crc_errors", "resyncs", "skipped_bytes", "bad_records",
                                                "missing_samples", "duplicates", "timeouts", "retries", "nacks",
                                                "link_losses", "port_errors", "faults_latched")},
        "missing_true": span - int(good.sum()),
        "stamp_error_ms": {"median": round(med, 3), "p99_abs_dev": q(dev, 99), "max_abs_dev": q(dev, 100),
                           "on_time_fraction": round(float(on_time.mean()), 4) if on_time.size else None,
                           "on_time_p99_abs_dev": q(dev[on_time], 99), "on_time_max_abs_dev": q(dev[on_time], 100),
                           "bridge_bound_ms_at_end": st.get("stamp_bound_ms")},
        "emulator_late_ms": {"p50": q(late_ms, 50), "p99": q(late_ms, 99), "max": q(late_ms, 100)},
        "clock_drift_ppm_estimated": st.get("clock_drift_ppm"),
    }
    inj = emu_j["injected"]
    det = st["crc_errors"] + st["resyncs"]
    res["all_errors_counted"] = bool(det >= inj.get("corrupt_packets", 0) + inj.get("garbage_bursts", 0)
                                     and st["missing_samples"] == res["missing_true"])
    # outages: recovery and stop
    evts = emu_j["events"]
    bev = br["events"]
    rec, stop = [], []
    for kind, start_ns, end_ns in emu_j["outages"]:
        t0, t1 = start_ns / 1e9, (end_ns or start_ns) / 1e9
        if kind in ("disconnect", "stall"):  # data outages: time from their end to the next published sample
            after = recv[recv > end_ns] if end_ns else recv[:0]
            rec.append(round(float(after[0] / 1e9 - t1), 3) if after.size else None)
        stops = [e[0] for e in _events(evts, "STOP_MOTOR") if e[0] >= t0]
        starts = [e[0] for e in _events(evts, "START_MOTOR") if e[0] >= t0]
        commanded = [e["t"] for e in bev if e["event"] == "stop_commanded" and e["t"] >= t0 - 0.05]
        board_stop = [e[0] for e in evts if e[1] == "motor" and ("IDLE" in e[2] or "FAULT" in e[2])
                      and t0 <= e[0] <= t1 + 0.5]
        first_stop = stops[0] if stops else None
        stop.append({
            "kind": kind,
            "bridge_stop_after_s": round(commanded[0] - t0, 3) if commanded else None,
            "stop_reached_board_after_s": round(first_stop - t0, 3) if first_stop else None,
            "stop_before_any_restart": bool(first_stop and (not starts or first_stop < starts[0])),
            "board_motor_stopped_after_s": round(board_stop[0] - t0, 3) if board_stop else None,
        })
    res["recovered_s"] = (None if None in rec else max(rec)) if rec else None
    if stop:
        res["stop_commanded"] = all(s["bridge_stop_after_s"] is not None and s["bridge_stop_after_s"] < 1.0
                                    and s["stop_before_any_restart"] for s in stop)
        res["outages"] = stop
    else:
        res["stop_commanded"] = None
    est_recv = sub["est_recv_ns"]
    res["_estimates"] = {"received": int(est_recv.size),
                         "last_s_before_end": round(float((recv[-1] - est_recv[-1]) / 1e9), 3) if est_recv.size and recv.size else None}
    return res


def fuzz(mb: float, seed: int = 7, chunk: int = 4096) -> dict:
    """Random bytes into a streaming session's parser: no exception may escape, no sample may come out."""
    from .link import LinkConfig, Session

    published = [0]
    s = Session(LinkConfig(port="none"), lambda st, v: published.__setitem__(0, published[0] + st.size))
    s.state = "streaming"
    rng = np.random.default_rng(seed)
    n = int(mb * 1e6)
    t0, c0 = time.perf_counter(), time.process_time()
    exc = None
    done = 0
    try:
        while done < n:
            k = min(chunk, n - done)
            s.feed(rng.bytes(k), time.time_ns(), time.monotonic())
            done += k
            if done % (1 << 20) < chunk:  # also fuzz with every control kind accepted (the handshake)
                s.parser.accept = {"async", "response", "nack", "ping", "beacon"} if (done >> 20) % 2 else \
                    {"async", "response", "nack"}
    except Exception as e:  # the bar: nothing escapes
        exc = repr(e)
    p = s.parser.stats
    return {"scenario": "fuzz", "bytes": done, "seconds": round(time.perf_counter() - t0, 2),
            "cpu_s": round(time.process_time() - c0, 2), "exception": exc, "samples_published": published[0],
            "frames_accepted": p.frames, "crc_errors": p.crc_errors, "resyncs": p.resyncs,
            "bad_records": s.st.bad_records, "pass": exc is None and published[0] == 0}


def run_bench(args) -> int:
    names = SCEN = list(scenarios(args)) + ["fuzz"]
    if args.scenarios != "all":
        names = [x.strip() for x in args.scenarios.split(",")]
        bad = [x for x in names if x not in SCEN]
        if bad:
            raise ValueError(f"unknown scenario {bad[0]!r}; choose from {', '.join(SCEN)}")
    specs = scenarios(args)
    env = bench_env()
    results = []
    load0 = os.getloadavg()
    for name in names:
        if name == "fuzz":
            if args.fuzz_mb > 0:
                results.append(fuzz(args.fuzz_mb))
            continue
        work = tempfile.mkdtemp(prefix=f"bldc-uart-{name}-")
        try:
            r = run_scenario(name, specs[name], work, env)
            r["load_avg_1min"] = round(os.getloadavg()[0], 2)
            r["pass"] = bool(_passes(r))
            results.append(r)
        except Exception as exc:
            results.append({"scenario": name, "error": str(exc), "pass": False})
        finally:
            if args.keep:
                os.makedirs(args.keep, exist_ok=True)
                shutil.copytree(work, os.path.join(args.keep, name), dirs_exist_ok=True)
            shutil.rmtree(work, ignore_errors=True)
        print(json.dumps({k: results[-1].get(k) for k in ("scenario", "sent", "published", "published_pct", "in_order",
                                                          "corrupt_published", "recovered_s", "stop_commanded",
                                                          "pass", "error")}, default=_plain), file=sys.stderr,
              flush=True)
    out = {"bench": "uart", "cores": os.cpu_count(), "load_avg_start": [round(x, 2) for x in load0],
           "load_avg_end": [round(x, 2) for x in os.getloadavg()], "bar_published_pct": BAR_PUBLISHED_PCT,
           "scenarios": results, "pass": all(r.get("pass") for r in results)}
    from bldc_core.cli import emit_json

    emit_json(out, args.json, default=_plain)
    return 0 if out["pass"] else 1


def _plain(o):
    return o.item() if hasattr(o, "item") else str(o)


def _passes(r) -> bool:
    if r["scenario"] == "clean":
        est = r.get("estimator", {"alive_at_end": True, "received": 1})
        return (r["published_pct"] >= BAR_PUBLISHED_PCT and r["in_order"] and r["stamps_monotonic"]
                and r["corrupt_published"] == 0 and est["alive_at_end"] and est["received"] > 0)
    ok = r["corrupt_published"] == 0 and r["in_order"] and r["all_errors_counted"] and r["bridge_alive_at_end"]
    if r.get("stop_commanded") is not None:
        ok = ok and r["stop_commanded"]
    if r.get("outages") and any(o["kind"] in ("disconnect", "stall") for o in r["outages"]):
        ok = ok and r["recovered_s"] is not None and r["recovered_s"] < 5.0
    return ok


# --- the counting subscriber (its own process) ---------------------------------------------------

def count_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="uart_link.bench count")
    ap.add_argument("--out", required=True)
    ap.add_argument("--estimate-topic", default="/bldc/estimate/ekf")
    ap.add_argument("--max", type=int, default=400000)
    ap.add_argument("--ref-period", type=float, default=2.0, help="s between speed-reference steps")
    a = ap.parse_args(argv)

    import rclpy
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from bldc_core import rosqos, topics
    from bldc_core.estimator_node import make_executor

    cap = a.max
    pos = np.zeros((cap, 6))
    stamp = np.zeros(cap, np.int64)
    recv = np.zeros(cap, np.int64)
    est = []
    n = [0]

    def on_sample(msg):
        i = n[0]
        if i < cap:
            recv[i] = time.time_ns()
            stamp[i] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            pos[i] = msg.position
        n[0] = i + 1

    levels = [10.0, 20.0, 30.0, 15.0, 25.0, 5.0]  # rad/s
    k = [0]
    rclpy.init()
    node = rclpy.create_node("uart_bench_counter")
    node.create_subscription(JointState, topics.SAMPLES, on_sample, rosqos.qos("samples"))
    node.create_subscription(TwistWithCovarianceStamped, a.estimate_topic, lambda m: est.append(time.time_ns()),
                             rosqos.qos("estimate"))
    ref = node.create_publisher(Float64, topics.SPEED_REF, rosqos.qos("speed_ref"))

    def step_ref():
        ref.publish(Float64(data=levels[k[0] % len(levels)]))
        k[0] += 1

    node.create_timer(a.ref_period, step_ref)
    ex = make_executor()
    ex.add_node(node)
    stop = [False]
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__(0, True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    print("ready", flush=True)
    while not stop[0]:
        ex.spin_once(timeout_sec=0.1)
    m = min(n[0], cap)
    np.savez(a.out, positions=pos[:m], stamps=stamp[:m], recv_ns=recv[:m], est_recv_ns=np.array(est, np.int64))
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["count"]:
        sys.exit(count_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} count --out FILE")
