"""Replay (bags of ours and rosbag2's), live = offline on a real recording, launch files, YAML vs node
parameters, `bldc up` with Ctrl-C, `bldc demo`."""

import ast
import json
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import yaml

from bldc_core import topics
from bldc_core.evaluate import evaluate_files

rclpy = pytest.importorskip("rclpy")
from bldc_tools import bag, bag_recording as br  # noqa: E402
from bldc_tools.launcher import DRIVES, ESTIMATORS, RECORDER, STACKS, installed  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BRINGUP = REPO / "ros2_ws" / "src" / "bldc_bringup"
DOMAIN = 120 + os.getpid() % 30
BLDC = [sys.executable, "-m", "bldc_core.cli"]


@pytest.fixture(scope="module")
def env():
    return dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")


@pytest.fixture
def ctx(env, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    c = rclpy.context.Context()
    rclpy.init(context=c)
    yield c
    rclpy.try_shutdown(context=c)


def node(spec):
    return next(s for s in ESTIMATORS if s.name == spec)


# --- launch files and YAML -----------------------------------------------------------------------

def _stub_launch(monkeypatch):
    made = []

    class Node:
        def __init__(self, **kw):
            self.kw = kw
            made.append(kw)

    class Thing:
        def __init__(self, *a, **kw):
            self.a, self.kw = a, kw

    mods = {"launch": types.ModuleType("launch"), "launch.actions": types.ModuleType("launch.actions"),
            "launch.conditions": types.ModuleType("launch.conditions"),
            "launch.substitutions": types.ModuleType("launch.substitutions"),
            "launch_ros": types.ModuleType("launch_ros"), "launch_ros.actions": types.ModuleType("launch_ros.actions"),
            "ament_index_python.packages": types.ModuleType("ament_index_python.packages")}
    mods["launch"].LaunchDescription = lambda entities: list(entities)
    mods["launch.actions"].DeclareLaunchArgument = Thing
    mods["launch.conditions"].IfCondition = Thing
    mods["launch.substitutions"].LaunchConfiguration = Thing
    mods["launch_ros.actions"].Node = Node
    mods["ament_index_python.packages"].get_package_share_directory = lambda pkg: str(BRINGUP)
    for k, m in mods.items():
        monkeypatch.setitem(sys.modules, k, m)
    return made


@pytest.mark.parametrize("stack", ["sim", "hw"])
def test_launch_file_starts_the_same_nodes_as_bldc_up(stack, monkeypatch):
    path = BRINGUP / "launch" / f"{stack}.launch.py"
    ast.parse(path.read_text())  # valid Python even where launch is not installed
    made = _stub_launch(monkeypatch)
    ns = {}
    exec(compile(path.read_text(), str(path), "exec"), ns)
    desc = ns["generate_launch_description"]()
    nodes = {(m["package"], m["executable"], m["name"]) for m in made}
    assert nodes == {(s.package, s.executable, s.name) for s in STACKS[stack]}
    rec = next(m for m in made if m["executable"] == RECORDER.executable)
    assert "condition" in rec, "the recorder runs only with record:=true"
    args = {d.a[0]: d.kw.get("default_value") for d in desc if hasattr(d, "a") and d.a}
    assert args["params_file"].endswith(f"config/{stack}.yaml") and Path(args["params_file"]).exists()
    # the launch file parameters every node with the same params file
    assert all(m["parameters"][0] is made[0]["parameters"][0] for m in made)
    # package.xml / setup.py install the launch and config files and declare a valid maintainer
    xml = (BRINGUP / "package.xml").read_text()
    assert "dev@bldc-icl.example.com" in xml and "ament_python" in xml
    assert "launch/*.launch.py" in (BRINGUP / "setup.py").read_text()


def _make_node(name, ctx):
    if name == "sim_node":
        from bldc_sim_node.node import SimNode
        return SimNode(context=ctx)
    if name == "recorder":
        from bldc_tools.recorder import Recorder
        return Recorder(context=ctx)
    if name == "uart_bridge_node":
        from uart_bridge_node.node import UartBridgeNode
        return UartBridgeNode(context=ctx)
    from bldc_core.estimator_node import EstimatorNode
    mod = __import__(f"{name}.node", fromlist=["OPTIONS", "_make"])
    return EstimatorNode(name, mod._make, mod.OPTIONS, context=ctx)


@pytest.mark.parametrize("stack", ["sim", "hw"])
def test_yaml_parameters_are_declared_by_their_nodes(stack, tmp_path, env, monkeypatch):
    cfg = BRINGUP / "config" / f"{stack}.yaml"
    sections = {k: v["ros__parameters"] for k, v in yaml.safe_load(cfg.read_text()).items()}
    assert set(sections) == {s.name for s in STACKS[stack]}
    extra = tmp_path / "out.yaml"
    extra.write_text(yaml.safe_dump({"recorder": {"ros__parameters": {"output": str(tmp_path / "x.mcap")}}}))
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    checked = []
    for name, params in sections.items():
        spec = next(s for s in STACKS[stack] if s.name == name)
        if not installed(spec):
            continue  # e.g. uart_bridge_node not built here
        c = rclpy.context.Context()
        rclpy.init(context=c, args=["--ros-args", "--params-file", str(cfg), "--params-file", str(extra)])
        try:
            n = _make_node(name, c)
            try:
                for k, v in params.items():
                    assert n.has_parameter(k), f"{cfg.name}: {name} does not declare {k!r}"
                    got = n.get_parameter(k).value
                    assert (list(got) if isinstance(got, (list, tuple)) else got) == v, (name, k, got, v)
                checked.append(name)
            finally:
                if name == "recorder":
                    n.close()
                n.destroy_node()
        finally:
            rclpy.try_shutdown(context=c)
    assert {"icl_estimator_node", "recorder", DRIVES[stack].name} & set(checked) >= {"icl_estimator_node", "recorder"}


# --- replay --------------------------------------------------------------------------------------

def _popen(args, env, log):
    return subprocess.Popen(args, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_replayed_real_recording_scores_like_offline_eval(validation_file, tmp_path, env):
    """CSV -> bag -> replay -> live icl/ekf nodes -> recorder -> bldc eval == bldc eval of the CSV (1 %)."""
    imp = tmp_path / "imp.mcap"
    br.import_csv(validation_file, imp)
    live = tmp_path / "live.mcap"
    procs = [_popen([sys.executable, "-m", "bldc_tools.recorder", "--ros-args", "-p", f"output:={live}"], env, tmp_path / "rec.log")]
    names = ["icl"] + (["ekf"] if installed(node("ekf_node")) else [])
    for n in names:
        spec = node({"icl": "icl_estimator_node", "ekf": "ekf_node"}[n])
        procs.append(_popen([sys.executable, "-m", spec.module], env, tmp_path / f"{n}.log"))
    try:
        deadline = time.monotonic() + 90  # the estimator nodes are up (model loaded) before the replay starts
        while not all(f"{n}: /bldc/samples" in (tmp_path / f"{n}.log").read_text() for n in names):
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
            time.sleep(0.2)
        r = subprocess.run(BLDC + ["replay", str(imp), "--rate", "2", "--wait-for", str(len(procs))], env=env,
                           capture_output=True, text=True, timeout=150)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "sent 30814 messages" in r.stdout
        time.sleep(1.0)
    finally:
        for p in procs[1:] + procs[:1]:
            p.send_signal(signal.SIGINT)
            p.wait(timeout=20)
    assert procs[0].returncode == 0, (tmp_path / "rec.log").read_text()
    offline = evaluate_files([validation_file], names)["files"][validation_file.name]["rmse_rpm"]
    got = evaluate_files([live], [])["files"][live.name]
    info = bag.info(live)["topics"]
    assert info[topics.SAMPLES]["count"] == 22010 and info[topics.CLOCK]["count"] == 22010
    for n in names:
        assert abs(got["rmse_rpm"][f"omega_{n}"] - offline[n]) <= 0.01 * offline[n], (n, got["rmse_rpm"], offline)
    assert got["rmse_rpm"]["omega_lab_meta"] == pytest.approx(offline["omega_meta"], abs=1e-3)


def test_replay_of_a_rosbag2_directory_republishes_every_message_with_clock(tmp_path, env, ctx):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from bldc_core import rosqos
    from bldc_core.estimator_node import make_executor

    from test_recording import js_bytes

    ts = get_typestore(Stores.ROS2_JAZZY)
    d = tmp_path / "lab_pc_bag"
    with Writer(d, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection(topics.SAMPLES, br.JOINT_STATE, typestore=ts)
        for k in range(1000):
            ns = 7 * 10**9 + k * 10**6
            w.write(c, ns, js_bytes(ns, (k, 0, 0, 0, 0, 1.0)))
    n = rclpy.create_node("replay_probe", context=ctx)
    got, clock = [], []
    n.create_subscription(JointState, topics.SAMPLES, lambda m: got.append(m.position[0]), rosqos.qos("samples"))
    n.create_subscription(Clock, topics.CLOCK, lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec), 1000)
    ex = make_executor(context=ctx)
    ex.add_node(n)
    p = subprocess.Popen(BLDC + ["replay", str(d), "--rate", "4", "--wait-for", "1"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while p.poll() is None and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    for _ in range(20):
        ex.spin_once(timeout_sec=0.05)
    out = p.stdout.read()
    assert p.returncode == 0, out
    assert got == list(range(1000)), f"{len(got)} of 1000 samples, in order"
    assert clock and clock[-1] == 7 * 10**9 + 999 * 10**6 and np.all(np.diff(clock) > 0)
    m = float(out.split(" in ")[1].split(" s")[0])
    assert 0.2 < m < 2.0, f"4x real time of 1 s took {m} s"
    n.destroy_node()


# --- bldc up and bldc demo -----------------------------------------------------------------------

@pytest.mark.slow
def test_bldc_up_records_and_stops_cleanly_on_ctrl_c(tmp_path, env):
    bagf = tmp_path / "up.mcap"
    p = subprocess.Popen(BLDC + ["up", "--sim", "--record", str(bagf), "--no-ekf", "--log-dir", str(tmp_path / "logs")],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.monotonic() + 90
    for line in p.stdout:
        lines.append(line)
        if "icl" in line and "rpm" in line and line.startswith("["):  # a status line with live estimates
            break
        assert time.monotonic() < deadline, "".join(lines)
    p.send_signal(signal.SIGINT)
    rest = p.communicate(timeout=60)[0]
    text = "".join(lines) + rest
    assert p.returncode == 0, text
    assert "stopped (Ctrl-C)" in text and "recorder rc 0" in text and "sim_node rc 0" in text, text
    info = bag.info(bagf)  # closed cleanly: it has a summary
    assert info["topics"][topics.SAMPLES]["count"] > 500 and info["topics"][topics.estimate_topic("icl")]["count"] > 20
    assert "sim_node" in bag.read_metadata(bagf).get("bldc_nodes", {})


@pytest.mark.slow
def test_bldc_demo_end_to_end(tmp_path, env):
    out = tmp_path / "demo"
    r = subprocess.run(BLDC + ["demo", "--duration", "4", "--out", str(out)], env=env, capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "RMSE (rpm)" in r.stdout and "steady" in r.stdout
    res = json.loads((out / "eval.json").read_text())
    f = res["files"]["demo.mcap"]["rmse_rpm"]
    assert np.isfinite(f["icl"]) and np.isfinite(f["omega_icl"])
    assert abs(f["omega_icl"] - f["icl"]) <= 0.05 * f["icl"] + 0.5, f
    assert (out / "report.html").stat().st_size > 10_000
