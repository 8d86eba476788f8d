"""Bags as `bldc_core.recording.Recording` tables, and lab CSVs as bags (no rclpy).

Bag -> Recording (`load_bag`, registered for `.mcap` with recording.register_reader): one row per
`/bldc/samples` message (sorted and de-duplicated by header stamp), lab CSV columns and units
(t s, va vb V, ia ib A, theta_e rad, omega rpm), `r` (rpm) from `/bldc/speed_ref` held between
messages, and one column `omega_<name>` (rpm) per `/bldc/estimate/<name>` topic: each estimate is
placed on the sample whose stamp it carries and held until the next one. Leading rows before the
decimation phase of the first estimate are dropped, so bldc eval's 100 Hz decimation (the nodes'
estimator.Decimator) picks exactly the samples the live estimators used.

CSV -> bag (`import_csv`): each 100 Hz CSV row becomes `repeat` identical 1 kHz samples stamped
t, t + 1 ms, ..., so the stream looks like a drive's and the estimator nodes, at their default
decimation 10, see exactly the CSV's samples, whichever of the copies they pick (docs/recording.md).
"""

from __future__ import annotations

import hashlib
import math
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from bldc_core import topics
from bldc_core.recording import Recording, RecordingError, read_csv
from bldc_core.units import RAD_S_PER_RPM, RPM_PER_RAD_S, TS_ESTIMATOR_S, TS_SAMPLE_S

from . import bag as bagmod

JOINT_STATE = "sensor_msgs/msg/JointState"
TWIST = "geometry_msgs/msg/TwistWithCovarianceStamped"
FLOAT64 = "std_msgs/msg/Float64"
#: CSV column of a lab estimate -> estimator name of its topic (lab_ so it never collides with a live node)
LAB_ESTIMATES = {"omega_meta": "lab_meta", "omega_ekf": "lab_ekf", "omega_obs": "lab_obs"}
_NS = 1_000_000_000
_IDX = {n: i for i, n in enumerate(topics.SAMPLE_FIELDS)}


def _stamp_ns(h) -> int:
    return int(h.stamp.sec) * _NS + int(h.stamp.nanosec)


def estimate_column(topic: str) -> str:
    return "omega_" + topic[len(topics.ESTIMATE_PREFIX):].replace("/", "_")


def load_bag(path) -> Recording:
    """A bag (.mcap file or rosbag2 directory) as a Recording; see the module doc."""
    path = Path(path)
    try:
        meta = bagmod.read_metadata(path)
        samples, refs, ests = [], [], {}
        for m in bagmod.iter_messages(path, topics=[topics.SAMPLES, topics.SPEED_REF, topics.ESTIMATE_PREFIX + "*"]):
            if m.topic == topics.SAMPLES:
                samples.append(m)
            elif m.topic == topics.SPEED_REF:
                refs.append(m)
            else:
                ests.setdefault(m.topic, []).append(m)
    except bagmod.BagError as exc:
        raise RecordingError(str(exc)) from None
    if not samples:
        raise RecordingError(f"{path}: no {topics.SAMPLES} messages; a scoreable bag needs the sample stream")
    n = len(samples)
    stamp = np.empty(n, np.int64)
    logt = np.empty(n, np.int64)
    vals = np.full((n, len(topics.SAMPLE_FIELDS)), np.nan)
    for i, m in enumerate(samples):
        js = bagmod.decode(JOINT_STATE, m.data)
        stamp[i] = _stamp_ns(js.header)
        logt[i] = m.log_time_ns
        pos = js.position
        names = tuple(js.name)
        if names == topics.SAMPLE_FIELDS:
            vals[i] = pos
        else:
            for j, name in enumerate(names):
                if name in _IDX and j < len(pos):
                    vals[i, _IDX[name]] = pos[j]
    order = np.argsort(stamp, kind="stable")
    stamp, logt, vals = stamp[order], logt[order], vals[order]
    keep = np.concatenate(([True], np.diff(stamp) > 0))
    duplicates = int(n - keep.sum())
    stamp, logt, vals = stamp[keep], logt[keep], vals[keep]
    bldc_meta = meta.get("bldc", {})
    origin = int(bldc_meta["time_origin_ns"]) if "time_origin_ns" in bldc_meta else int(stamp[0])
    cols = {"t": (stamp - origin) / 1e9, "va": vals[:, 0], "vb": vals[:, 1], "ia": vals[:, 2], "ib": vals[:, 3],
            "theta_e": vals[:, 4], "omega": vals[:, 5] * RPM_PER_RAD_S}
    if refs:
        rt = np.array([m.log_time_ns for m in refs], np.int64)
        rv = np.array([bagmod.decode(FLOAT64, m.data).data for m in refs]) * RPM_PER_RAD_S
        o = np.argsort(rt, kind="stable")
        idx = np.searchsorted(rt[o], logt, side="right") - 1
        cols["r"] = np.where(idx >= 0, rv[o][np.maximum(idx, 0)], np.nan)
    unmatched, phases = {}, []
    for topic, msgs in sorted(ests.items()):
        col = np.full(len(stamp), np.nan)
        st = np.empty(len(msgs), np.int64)
        w = np.empty(len(msgs))
        for i, m in enumerate(msgs):
            tw = bagmod.decode(TWIST, m.data)
            st[i] = _stamp_ns(tw.header)
            w[i] = tw.twist.twist.angular.z * RPM_PER_RAD_S
        pos = np.clip(np.searchsorted(stamp, st), 0, len(stamp) - 1)
        hit = stamp[pos] == st
        unmatched[topic] = int((~hit).sum())
        col[pos[hit]] = w[hit]
        have = np.zeros(len(stamp), bool)
        have[pos[hit]] = True
        # hold each estimate until the next one (the latest estimate at every sample time)
        last = np.maximum.accumulate(np.where(have, np.arange(len(stamp)), -1))
        cols[estimate_column(topic)] = np.where(last >= 0, col[np.maximum(last, 0)], np.nan)
        phases.append(pos[hit])
    trimmed = 0
    ts = float(np.median(np.diff(cols["t"]))) if len(stamp) > 1 else math.nan
    if phases and math.isfinite(ts) and ts < 0.9 * TS_ESTIMATOR_S:
        step = int(round(TS_ESTIMATOR_S / ts))
        firsts = [int(p.min()) for p in phases if p.size]
        if firsts:  # start on the decimation phase of the first estimate (the estimators lock on their first sample)
            trimmed = min(firsts) % step
            cols = {k: v[trimmed:] for k, v in cols.items()}
    rec_meta = {"source": str(path), "format": "mcap", "t0_ns": origin, "samples": len(stamp),
                "duplicate_samples": duplicates, "unmatched_estimates": unmatched, "trimmed_rows": trimmed,
                "metadata": meta.get("bldc", {}), "estimates": {t: len(m) for t, m in ests.items()}}
    if not len(cols["t"]):
        raise RecordingError(f"{path}: no samples left after aligning the estimates")
    return Recording(cols, name=path.stem if path.is_file() else path.name, meta=rec_meta)


def register() -> None:
    """Make bldc_core.recording.load_recording (and so `bldc eval`) read .mcap bags."""
    from bldc_core.recording import register_reader

    register_reader(".mcap", load_bag)


# --- CSV -> bag ----------------------------------------------------------------------------------

def git_revision(start: Path | None = None) -> str:
    """`git describe`-like revision of the source tree (+'-dirty'), '' outside a checkout."""
    import subprocess

    where = start or Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return ""
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return rev.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return ""


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for p in ("bldc_core", "bldc_sim_node", "icl_estimator_node", "ekf_node", "bldc_tools", "uart_bridge_node",
              "rclpy", "mcap", "rosbags"):
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            pass
    return out


def import_csv(csv_path, out, repeat: int | None = None, overwrite: bool = False, extra_meta: dict | None = None,
               chunk_size: int = bagmod.DEFAULT_CHUNK_SIZE) -> dict:
    """Lab CSV (100 Hz, rpm) -> bag on the contract topics (SI). `repeat` copies per row at 1 ms
    (default: CSV period / 1 ms, i.e. 10 for the lab's 100 Hz); repeat=1 keeps the CSV rate (then run
    the estimator nodes with decimation 1)."""
    src = Path(csv_path)
    rec = read_csv(src)
    ts = rec.ts_s
    step_ns = round(TS_SAMPLE_S * _NS)
    if repeat is None:
        repeat = max(1, int(round(ts / TS_SAMPLE_S)))
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    t_ns = np.round(rec["t"] * _NS).astype(np.int64)
    gap = np.diff(t_ns)
    if repeat > 1 and gap.size and gap.min() < repeat * step_ns:
        raise ValueError(f"{src}: rows {gap.min() / 1e6:.3f} ms apart cannot hold {repeat} copies 1 ms apart; "
                         f"use --repeat {max(1, int(gap.min() // step_ns))}")
    if t_ns[0] < 0:
        raise ValueError(f"{src}: negative time stamps cannot be ROS stamps (first t = {rec['t'][0]} s)")
    ts_store = bagmod.typestore()
    Time, Header = ts_store.types["builtin_interfaces/msg/Time"], ts_store.types["std_msgs/msg/Header"]
    JS = ts_store.types[JOINT_STATE]
    nan6 = np.full(len(topics.SAMPLE_FIELDS), np.nan)
    names = list(topics.SAMPLE_FIELDS)
    lab = {c: n for c, n in LAB_ESTIMATES.items() if c in rec}
    meta = {"kind": "import", "source_csv": str(src), "source_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
            "rows": str(len(rec)), "csv_period_s": f"{ts:.6g}", "repeat": str(repeat),
            "mapping": (f"each CSV row -> {repeat} identical {topics.SAMPLES} messages stamped t + k*1 ms "
                        f"(k < {repeat}); r -> {topics.SPEED_REF} (rad/s) per row; "
                        + ", ".join(f"{c} -> {topics.estimate_topic(n)}" for c, n in lab.items())),
            "time_origin_ns": "0", "start_time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "git_revision": git_revision(), "versions": versions()}
    stem = src.stem
    if stem.startswith("inertia"):
        meta["load"] = stem.split("_")[0]
        meta["motor"] = "Maxon EC-i 40 (lab rig, Colombo et al. 2025)"
    meta.update(extra_meta or {})
    counts = {}
    with bagmod.BagWriter(out, overwrite=overwrite, chunk_size=chunk_size, fsync_interval_s=0,
                          flush_interval_s=1e9) as w:
        w.add_metadata("bldc", meta)
        c_s = w.add_topic(topics.SAMPLES, JOINT_STATE)
        c_r = w.add_topic(topics.SPEED_REF, FLOAT64) if "r" in rec else None
        c_e = {c: w.add_topic(topics.estimate_topic(n), TWIST) for c, n in lab.items()}
        va, vb, ia, ib, th = (rec[c] for c in ("va", "vb", "ia", "ib", "theta_e"))
        om = rec["omega"] * RAD_S_PER_RPM
        for k in range(len(rec)):
            pos = np.array([va[k], vb[k], ia[k], ib[k], th[k], om[k]])
            for j in range(repeat):
                ns = int(t_ns[k]) + j * step_ns
                msg = JS(header=Header(stamp=Time(sec=ns // _NS, nanosec=ns % _NS), frame_id="lab_csv"),
                         name=names, position=pos, velocity=nan6, effort=nan6)
                w.write(c_s, ns, bagmod.encode(JOINT_STATE, msg))
                if j == 0:
                    if c_r is not None:
                        w.write(c_r, ns, bagmod.encode(FLOAT64, ts_store.types[FLOAT64](data=float(rec["r"][k]) * RAD_S_PER_RPM)))
                    for col, cid in c_e.items():
                        w.write(cid, ns, _twist_bytes(ns, LAB_ESTIMATES[col], float(rec[col][k]) * RAD_S_PER_RPM))
        counts = {t: e["count"] for t, e in w.topics.items()}
    return {"csv": str(src), "out": str(out), "rows": len(rec), "repeat": repeat, "messages": counts,
            "duration_s": round(float(rec["t"][-1] - rec["t"][0]) + (repeat - 1) * TS_SAMPLE_S, 6)}


def _twist_bytes(ns: int, name: str, omega_rad_s: float, variance: float = -1.0) -> bytes:
    s = bagmod.typestore()
    T = s.types
    cov = np.zeros(36)
    cov[35] = variance
    z = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = T[TWIST](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // _NS, nanosec=ns % _NS),
                                                    frame_id=name),
                   twist=T["geometry_msgs/msg/TwistWithCovariance"](
                       twist=T["geometry_msgs/msg/Twist"](linear=z, angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=omega_rad_s)),
                       covariance=cov))
    return bagmod.encode(TWIST, msg)


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


register()  # importing this module is enough for load_recording / bldc eval to read .mcap
