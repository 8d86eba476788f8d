"""MCAP bags (bldc_tools.bag): ROS 2 format, rosbags compatibility, crash recovery, errors; CSV import and
the bag reader of `bldc eval`; the recorder node killed and interrupted for real."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bldc_core import topics
from bldc_core.evaluate import evaluate_files, segments, to_estimator_rate
from bldc_core.recording import load_recording, read_csv

bag = pytest.importorskip("bldc_tools.bag")
from bldc_tools import bag_recording as br  # noqa: E402

DOMAIN = 60 + os.getpid() % 30
JS, TW = br.JOINT_STATE, br.TWIST


def js_bytes(ns, values=(1.0, 2.0, 3.0, 4.0, 0.5, 10.0)):
    T = bag.typestore().types
    nan6 = np.full(6, np.nan)
    msg = T[JS](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                                 frame_id="test"),
                name=list(topics.SAMPLE_FIELDS), position=np.array(values, float), velocity=nan6, effort=nan6)
    return bag.encode(JS, msg)


def write_bag(path, n=2000, flush_every=None, **kw):
    """n 1 kHz samples + an estimate every 10th; returns the writer (closed unless flush_every is set)."""
    w = bag.BagWriter(path, overwrite=True, flush_interval_s=1e9, **kw)
    cs = w.add_topic(topics.SAMPLES, JS)
    ce = w.add_topic(topics.estimate_topic("icl"), TW)
    for k in range(n):
        ns = 1_000_000_000 + k * 1_000_000
        w.write(cs, ns, js_bytes(ns, (k, 0, 0, 0, 0, 1.0)))
        if k % 10 == 0:
            w.write(ce, ns, br._twist_bytes(ns, "icl", 1.5))
        if flush_every and (k + 1) % flush_every == 0:
            w.flush()
    return w


def rosbags_read(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    counts, stamps = {}, {}
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for con, _, raw in r.messages():
            m = r.deserialize(raw, con.msgtype)
            counts[con.topic] = counts.get(con.topic, 0) + 1
            if hasattr(m, "header"):
                stamps.setdefault(con.topic, []).append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
    return counts, stamps


# --- format --------------------------------------------------------------------------------------

def test_bag_is_standard_ros2_mcap_and_rosbags_reads_it(tmp_path):
    from mcap.reader import make_reader

    p = tmp_path / "a.mcap"
    write_bag(p, 500).close()
    with open(p, "rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros2"
        s = r.get_summary()
        assert {sc.encoding for sc in s.schemas.values()} == {"ros2msg"}
        assert {sc.name for sc in s.schemas.values()} == {JS, TW}
        js_schema = next(sc for sc in s.schemas.values() if sc.name == JS).data.decode()
        assert js_schema.startswith("std_msgs/Header header") and "MSG: builtin_interfaces/Time" in js_schema
        assert {c.message_encoding for c in s.channels.values()} == {"cdr"}
        for c in s.channels.values():
            import yaml
            q = yaml.safe_load(c.metadata["offered_qos_profiles"])
            assert q[0]["reliability"] == "reliable" and q[0]["history"] == "keep_last"
            assert c.metadata["topic_type_hash"].startswith("RIHS01_")
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    import yaml
    info = yaml.safe_load(meta["rosbag2"]["serialized_metadata"])
    assert info["storage_identifier"] == "mcap" and info["message_count"] == 550
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]} == \
        {topics.SAMPLES: 500, topics.estimate_topic("icl"): 50}
    counts, stamps = rosbags_read(p)
    assert counts == {topics.SAMPLES: 500, topics.estimate_topic("icl"): 50}
    assert np.all(np.diff(stamps[topics.SAMPLES]) == 1_000_000)
    i = bag.info(p)
    assert i["messages"] == 550 and i["topics"][topics.SAMPLES]["rate_hz"] == pytest.approx(1000, rel=0.01)


def test_rclpy_serialized_messages_pass_rosbags(tmp_path):
    """What the recorder stores are rclpy's own CDR bytes: check rosbags accepts the contract messages."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import serialize_message

    from bldc_core import msgconv
    from bldc_core.estimator import Estimate

    p = tmp_path / "r.mcap"
    with bag.BagWriter(p) as w:
        cs, ce = w.add_topic(topics.SAMPLES, JS), w.add_topic(topics.estimate_topic("ekf"), TW)
        cr = w.add_topic(topics.SPEED_REF, br.FLOAT64)
        for k in range(20):
            w.write(cs, k, serialize_message(msgconv.values_to_msg(k * 1_000_000, [k, 1, 2, 3, 4, 5], "sim")))
            w.write(ce, k, serialize_message(msgconv.estimate_to_msg(Estimate(k * 1e-3, 3.0, 0.1, "ekf"))))
            w.write(cr, k, serialize_message(msgconv.speed_ref_to_msg(10.0)))
    counts, _ = rosbags_read(p)
    assert counts == {topics.SAMPLES: 20, topics.estimate_topic("ekf"): 20, topics.SPEED_REF: 20}


# --- crash safety --------------------------------------------------------------------------------

def test_truncated_file_is_refused_then_recovered_up_to_the_last_chunk(tmp_path):
    p = tmp_path / "crash.mcap"
    w = write_bag(p, 1000, flush_every=100)  # 10 chunks on disk ...
    cs = w.topics[topics.SAMPLES]["id"]
    for k in range(1000, 1050):  # ... and an open chunk that a crash loses
        w.write(cs, 10**9 + k * 10**6, js_bytes(10**9 + k * 10**6))
    w._file.flush()
    w.abort()
    with pytest.raises(bag.BagError, match="bldc bag recover"):
        list(bag.iter_messages(p))
    rep = bag.recover(p)
    assert rep["topics"] == {topics.SAMPLES: 1000, topics.estimate_topic("icl"): 100}
    counts, stamps = rosbags_read(rep["out"])
    assert counts[topics.SAMPLES] == 1000 and np.all(np.diff(stamps[topics.SAMPLES]) == 10**6)
    # a file cut in the middle of a chunk: the partial chunk is dropped, everything before it kept
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    rep2 = bag.recover(cut, tmp_path / "cut_fixed.mcap")
    n = rep2["topics"][topics.SAMPLES]
    assert 500 <= n < 1000 and n % 100 == 0 and "truncated" in rep2["stopped_at"]
    assert rosbags_read(rep2["out"])[0][topics.SAMPLES] == n
    # metadata records survive recovery
    assert "bldc_recovery" in bag.read_metadata(rep2["out"])


def test_flush_interval_closes_chunks_by_time(tmp_path):
    w = bag.BagWriter(tmp_path / "t.mcap", flush_interval_s=0.05)
    c = w.add_topic(topics.SAMPLES, JS)
    w.write(c, 1, js_bytes(1))
    assert not w.poll()
    time.sleep(0.06)
    assert w.poll() and w.chunks_flushed == 1
    size = (tmp_path / "t.mcap").stat().st_size
    w.abort()
    assert bag.recover(tmp_path / "t.mcap")["messages"] == 1 and size > 100


def test_disk_full_and_unwritable_paths_give_clear_errors(tmp_path):
    with pytest.raises(bag.BagError, match="disk full"):
        bag.BagWriter("/dev/full", overwrite=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(bag.BagError, match="not a directory"):
        bag.BagWriter(tmp_path / "file" / "x.mcap")
    (tmp_path / "exists.mcap").write_text("x")
    with pytest.raises(bag.BagError, match="exists"):
        bag.BagWriter(tmp_path / "exists.mcap")

    class FullAfter:  # a disk that fills up mid-recording
        def __init__(self, f, limit):
            self.f, self.left = f, limit

        def write(self, b):
            if len(b) > self.left:
                raise OSError(errno.ENOSPC, "No space left on device")
            self.left -= len(b)
            return self.f.write(b)

        def __getattr__(self, k):
            return getattr(self.f, k)

    p = tmp_path / "full.mcap"
    w = bag.BagWriter(p, chunk_size=4096)
    w._file = FullAfter(w._file, 20_000)
    w._w._Writer__stream = w._file
    c = w.add_topic(topics.SAMPLES, JS)
    with pytest.raises(bag.BagError, match=r"disk full while writing.*bldc bag recover"):
        for k in range(2000):
            w.write(c, k, js_bytes(k))
    w.abort()
    assert bag.recover(p)["messages"] > 0


# --- CSV import and the bag reader of bldc eval --------------------------------------------------

@pytest.fixture(scope="module")
def imported(validation_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("imp") / "inertia13.mcap"
    res = br.import_csv(validation_file, out)
    return validation_file, out, res


def test_import_maps_each_csv_row_to_ten_identical_1khz_samples(imported):
    csv, out, res = imported
    rec_csv = read_csv(csv)
    assert res["repeat"] == 10 and res["messages"][topics.SAMPLES] == 10 * len(rec_csv)
    assert res["messages"][topics.estimate_topic("lab_meta")] == len(rec_csv)
    counts, stamps = rosbags_read(out)
    assert counts[topics.SAMPLES] == 10 * len(rec_csv)
    assert np.all(np.diff(stamps[topics.SAMPLES]) == 1_000_000)
    meta = bag.read_metadata(out)["bldc"]
    assert meta["repeat"] == "10" and meta["load"] == "inertia13" and len(meta["source_sha256"]) == 64
    rec = load_recording(out)  # registered reader for .mcap
    assert len(rec) == 10 * len(rec_csv)
    back = to_estimator_rate(rec)  # the nodes' decimation picks exactly the CSV rows back
    assert len(back) == len(rec_csv)
    for col, bcol in (("t", "t"), ("ia", "ia"), ("ib", "ib"), ("va", "va"), ("vb", "vb"), ("theta_e", "theta_e"),
                      ("omega", "omega"), ("r", "r"), ("omega_meta", "omega_lab_meta"), ("omega_ekf", "omega_lab_ekf")):
        np.testing.assert_allclose(back[bcol], rec_csv[col], rtol=1e-12, atol=1e-9, err_msg=col)


def test_eval_of_the_imported_bag_equals_eval_of_the_csv(imported):
    csv, out, _ = imported
    res = evaluate_files([csv, out], ["icl"])
    a, b = res["files"][csv.name], res["files"][out.name]
    assert a["rmse_rpm"]["icl"] == b["rmse_rpm"]["icl"]
    assert a["rmse_rpm"]["omega_meta"] == b["rmse_rpm"]["omega_lab_meta"]
    assert set(a["segments"]) >= {"steady", "transient"} and a["segments"] == {
        k: {**v, "rmse_rpm": {n.replace("omega_lab_", "omega_"): x for n, x in v["rmse_rpm"].items()}}
        for k, v in b["segments"].items()}


def test_rosbag2_directory_written_like_ros2_bag_record(tmp_path):
    """A bag the way `ros2 bag record -s mcap` leaves it: a directory with metadata.yaml + <name>_0.mcap."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    d = tmp_path / "rosbag2_2026_01_01-00_00_00"
    with Writer(d, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection(topics.SAMPLES, JS, typestore=ts)
        ce = w.add_connection(topics.estimate_topic("icl"), TW, typestore=ts)
        for k in range(300):
            ns = 5 * 10**9 + k * 10**6
            w.write(c, ns + 200_000, js_bytes(ns, (k, 0, 0, 0, 0, 2.0)))
            if k % 10 == 3:
                w.write(ce, ns + 400_000, br._twist_bytes(ns, "icl", 3.0))
    assert (d / "metadata.yaml").exists()
    assert bag.bag_files(d)[0].suffix == ".mcap"
    rec = br.load_bag(d)
    assert rec.meta["trimmed_rows"] == 3 and len(rec) == 297  # starts on the estimates' decimation phase
    np.testing.assert_allclose(rec["omega"], 2.0 * 60 / (2 * np.pi))
    assert np.all(np.isfinite(rec["omega_icl"])) and rec["va"][0] == 3.0
    assert bag.info(d)["topics"][topics.SAMPLES]["count"] == 300


def test_segments_and_report(tmp_path, imported):
    csv, out, _ = imported
    t = np.arange(0, 10, 0.01)
    r = np.where(t < 5, 100.0, 300.0)
    seg = segments(t, r, r)
    assert seg["transient"][(t >= 5) & (t < 6)].all() and not seg["transient"][t < 5].any()
    assert seg["50-125 rpm"][t < 5].all() and seg["250-500 rpm"][t >= 5].all()
    from bldc_tools.report import write_report

    series = {}
    res = evaluate_files([csv], ["icl"], series_out=series)
    html = write_report(res, series, tmp_path / "r.html").read_text()
    assert "<img" in html and "steady" in html and "icl" in html
    png = write_report(res, series, tmp_path / "r.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
    cli = subprocess.run([sys.executable, "-m", "bldc_core.cli", "eval", str(out), "--estimators", "icl",
                          "--json", str(tmp_path / "e.json"), "--segments"], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    j = json.loads((tmp_path / "e.json").read_text())
    assert j["files"][out.name]["rmse_rpm"]["icl"] == res["files"][csv.name]["rmse_rpm"]["icl"]
    assert "transient" in cli.stdout


# --- the recorder node, for real -----------------------------------------------------------------

@pytest.fixture(scope="module")
def ros_env():
    pytest.importorskip("rclpy")
    return dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")


def start_recorder(path, env, *params):
    args = [x for p in (f"output:={path}", "overwrite:=true", *params) for x in ("-p", p)]
    return subprocess.Popen([sys.executable, "-m", "bldc_tools.recorder", "--ros-args", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stream(env, seconds, until=None):
    """Publish 1 kHz samples + 100 Hz /bldc/estimate/icl from a child process; returns (stamp, sent) arrays."""
    code = f"""
import time, numpy as np, rclpy, signal, sys
from sensor_msgs.msg import JointState
from geometry_msgs.msg import TwistWithCovarianceStamped
from bldc_core import msgconv, rosqos, topics
from bldc_core.estimator import Estimate
rclpy.init()
n = rclpy.create_node("test_src")
ps = n.create_publisher(JointState, topics.SAMPLES, rosqos.qos("samples"))
pe = n.create_publisher(TwistWithCovarianceStamped, topics.estimate_topic("icl"), rosqos.qos("estimate"))
t = time.monotonic() + 30
while (ps.get_subscription_count() < 1 or pe.get_subscription_count() < 1) and time.monotonic() < t:
    time.sleep(0.05)
time.sleep(0.3)
log = []
t0 = time.time_ns(); start = time.monotonic(); m = None
for k in range(int({seconds} * 1000)):
    d = start + k * 1e-3 - time.monotonic()
    if d > 0: time.sleep(d)
    ns = t0 + k * 1000000
    m = msgconv.values_to_msg(ns, [k, 0, 0, 0, 0, 1.0], "t", m)
    ps.publish(m)
    if k % 10 == 0:
        pe.publish(msgconv.estimate_to_msg(Estimate(ns / 1e9, 1.0, 0.1, "icl"), stamp=m.header.stamp))
    log.append((ns, time.time_ns()))
    print(k, flush=True) if k % 500 == 0 else None
from rclpy.duration import Duration
ps.wait_for_all_acked(Duration(seconds=2)); pe.wait_for_all_acked(Duration(seconds=2))
np.save(sys.argv[1], np.array(log))
"""
    return code


def test_recorder_sigint_closes_cleanly_and_sigkill_is_recoverable(tmp_path, ros_env):
    src_code = stream(ros_env, 4.0)
    for sig in (signal.SIGINT, signal.SIGKILL):
        p = tmp_path / f"rec_{sig.name}.mcap"
        rec = start_recorder(p, ros_env, "flush_interval_s:=0.1", "metadata:=[load=test, motor=m]")
        src = subprocess.Popen([sys.executable, "-c", src_code, str(tmp_path / f"log_{sig.name}.npy")], env=ros_env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        kill_ns = None
        if sig == signal.SIGKILL:
            for line in src.stdout:  # kill mid-stream, 3 s in
                if line.strip() == "3000":
                    kill_ns = time.time_ns()
                    rec.send_signal(signal.SIGKILL)
                    break
        out, _ = src.communicate(timeout=60)
        assert src.returncode == 0, out
        log = np.load(tmp_path / f"log_{sig.name}.npy")
        if sig == signal.SIGINT:
            time.sleep(0.5)
            rec.send_signal(signal.SIGINT)
            text = rec.communicate(timeout=20)[0]
            assert rec.returncode == 0, text
            counts, stamps = rosbags_read(p)
            assert counts[topics.SAMPLES] == len(log), "a cleanly closed recording holds every sample"
            assert counts[topics.estimate_topic("icl")] == (len(log) + 9) // 10
            meta = bag.read_metadata(p)
            assert json.loads(meta["bldc"]["start_time_ns"]) > 0 and meta["bldc"]["load"] == "test"
            assert meta["bldc"]["git_revision"] != "" or not (Path(__file__).parents[1] / ".git").exists()
        else:
            rec.wait(timeout=10)
            with pytest.raises(bag.BagError):
                bag.info(p)
            rep = bag.recover(p)
            counts, stamps = rosbags_read(rep["out"])
            before = int(np.sum(log[:, 1] < kill_ns))
            got = np.array(sorted(stamps[topics.SAMPLES]))
            assert np.all(np.diff(got) == 1_000_000), "the recovered samples are a gap-free prefix"
            # flush 0.1 s: at most the open chunk (+ what was in flight) is lost
            assert counts[topics.SAMPLES] >= before - 400, (counts, before)


def test_recorder_bad_output_exits_with_a_clear_error(tmp_path, ros_env):
    (tmp_path / "f").write_text("")
    r = subprocess.run([sys.executable, "-m", "bldc_tools.recorder", "--ros-args", "-p", f"output:={tmp_path}/f/x.mcap"],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a directory" in r.stderr
    r = subprocess.run([sys.executable, "-m", "bldc_tools.recorder", "--ros-args", "-p", "output:=/dev/full",
                        "-p", "overwrite:=true"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "disk full" in r.stderr
