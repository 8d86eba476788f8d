"""The sim node and its message conversions: a real node process streaming to this test's subscriber."""

import dataclasses
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from bldc_core import msgconv
from bldc_core.estimator import Estimate, Sample
from bldc_core.params import MotorParams, SimParams
from bldc_core.topics import SAMPLE_FIELDS, SAMPLES, SPEED_REF
from bldc_sim.effects import Effects
from bldc_sim.stream import CatchUpPacer, SimStream

rclpy = pytest.importorskip("rclpy")

DOMAIN = 150 + os.getpid() % 80  # private DDS domain: other runs on this machine must not leak in


@pytest.fixture(scope="module")
def ros_env():
    old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update(ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    yield dict(os.environ, PYTHONUNBUFFERED="1")
    for k, v in old.items():
        os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


@pytest.fixture
def ctx(ros_env):
    c = rclpy.context.Context()
    rclpy.init(context=c)
    yield c
    rclpy.try_shutdown(context=c)


def run_node(*params, env, timeout=20):
    args = [x for p in params for x in ("-p", p)]
    return subprocess.run([sys.executable, "-m", "bldc_sim_node.node", "--ros-args", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


# --- conversions ---------------------------------------------------------------------------------

def test_sample_roundtrip_and_rosbags_accepts_it():
    s = Sample(1234.5678905, 1.5, -2.0, 0.25, -0.125)
    msg = msgconv.sample_to_msg(s, theta_e_rad=3.0, omega_rad_s=42.0, frame_id="sim")
    assert tuple(msg.name) == SAMPLE_FIELDS and len(msg.velocity) == len(msg.effort) == len(SAMPLE_FIELDS)
    back = msgconv.msg_to_sample(msg)
    assert (back.sample.va, back.sample.vb, back.sample.ia, back.sample.ib) == (1.5, -2.0, 0.25, -0.125)
    assert abs(back.sample.t_s - s.t_s) < 1e-6 and (back.theta_e_rad, back.omega_rad_s) == (3.0, 42.0)
    msg.name = ["omega", "i_beta", "i_alpha", "v_beta", "v_alpha"]  # other order, no theta_e
    msg.position = [7.0, 4.0, 3.0, 2.0, 1.0]
    back = msgconv.msg_to_sample(msg)
    assert (back.sample.va, back.sample.ib, back.omega_rad_s) == (1.0, 4.0, 7.0) and math.isnan(back.theta_e_rad)
    msg.name, msg.position = ["v_alpha"], [1.0]
    with pytest.raises(ValueError, match="i_alpha"):
        msgconv.msg_to_sample(msg)
    rosbags = pytest.importorskip("rosbags.typesys")
    from rclpy.serialization import serialize_message

    ts = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
    m = msgconv.values_to_msg(10**18 + 5, range(6), "sim")
    d = ts.deserialize_cdr(serialize_message(m), "sensor_msgs/msg/JointState")
    assert list(d.name) == list(SAMPLE_FIELDS) and list(d.position) == list(map(float, range(6)))
    assert (d.header.stamp.sec, d.header.stamp.nanosec) == (10**9, 5)


def test_estimate_and_speed_ref_roundtrip():
    msg = msgconv.estimate_to_msg(Estimate(2.5, 31.4, 0.04, "ekf"))
    assert msg.header.frame_id == "ekf" and msg.twist.twist.angular.z == 31.4 and msg.twist.covariance[35] == 0.04
    e = msgconv.msg_to_estimate(msg)
    assert (e.t_s, e.omega_rad_s, e.variance, e.name, e.valid) == (2.5, 31.4, 0.04, "ekf", True)
    msg = msgconv.estimate_to_msg(Estimate(2.5, 31.4, name="icl"))  # no variance -> -1
    assert msg.twist.covariance[35] == -1.0 and math.isnan(msgconv.msg_to_estimate(msg).variance)
    assert not msgconv.msg_to_estimate(msgconv.estimate_to_msg(Estimate(0, 1.0, valid=False))).valid
    assert msgconv.msg_to_speed_ref(msgconv.speed_ref_to_msg(12.5)) == 12.5
    with pytest.raises(ValueError, match="finite"):
        msgconv.msg_to_speed_ref(msgconv.speed_ref_to_msg(math.nan))


# --- stream and pacing (pure) --------------------------------------------------------------------

def test_stream_matches_offline_simulation():
    from bldc_sim import simulate
    from bldc_sim.profiles import fixed_profile

    st = SimStream(profile="fixed", seed=3)
    rows = np.array([st.next() for _ in range(1500)])
    log = simulate(SimParams(), fixed_profile(1)[:, :1500], seed=3, log_1khz=True).log_1khz
    for i, c in enumerate(("t", "va", "vb", "ia", "ib", "theta_e")):
        np.testing.assert_allclose(rows[:, i], log[c][0], atol=1e-12, err_msg=c)
    np.testing.assert_allclose(rows[:, 6] * 60 / (2 * np.pi), log["omega"][0], atol=1e-9)
    assert rows[-1, 6] > 5.0  # 100 rpm step from 0.5 s


def test_catch_up_pacer_sends_backlog_and_caps_it():
    now = [0.0]
    p = CatchUpPacer(1e-3, max_lag_s=0.1, clock=lambda: now[0])
    p.start()
    assert p.due() == 1
    p.mark_sent()
    now[0] = 0.0505  # 50 ms stall: samples 1..50 are due
    assert p.due() == 50
    p.mark_sent(50)
    now[0] = 1.0  # 950 ms stall > max lag: keep the last 100 ms
    n = p.due()
    assert n == 100 and p.skipped == 850
    p.mark_sent(n)
    now[0] = 1.0005
    assert p.due() == 0 and p.wait_s() == pytest.approx(0.0005)


# --- the node ------------------------------------------------------------------------------------

def test_parameters_declared_from_dataclasses_and_bad_ones_named(ctx):
    from rclpy.parameter import Parameter

    from bldc_sim_node.node import SimNode

    node = SimNode(context=ctx, parameter_overrides=[Parameter("motor.rs_ohm", value=0.5)])
    try:
        for name, default in {**SimParams().as_flat_dict(),
                              **{f"effects.{k}": v for k, v in dataclasses.asdict(Effects()).items()}}.items():
            expect = 0.5 if name == "motor.rs_ohm" else default
            assert node.get_parameter(name).value == expect, name
            assert node.describe_parameter(name).description, name
        assert "ohm" in node.describe_parameter("motor.rs_ohm").description
        assert node.stream.plant.rs[0] == 0.5 and MotorParams().rs_ohm != 0.5
    finally:
        node.destroy_node()
    for bad, needle in (("load.jd_kgm2", "load.jd_kgm2"), ("effects.j_scale", "j_scale"),
                        ("motor.rs_ohmm", "motor.rs_ohmm"), ("duration", "duration")):
        with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
            SimNode(context=ctx, parameter_overrides=[Parameter(bad, value=-1.0)])


def test_bldc_sim_node_flags_become_ros_args():
    from bldc_core.cli import build_parser
    from bldc_sim_node.bench import node_ros_args

    a = build_parser().parse_args(["sim", "node", "--profile", "none", "--fast", "--param", "motor.rs_ohm=0.3",
                                   "--effect", "dead_time_v=0.5", "--ros-args", "-p", "seed:=4"])
    assert node_ros_args(a) == ["--ros-args", "-p", "profile:=none", "-p", "realtime:=false", "-p",
                                "motor.rs_ohm:=0.3", "-p", "effects.dead_time_v:=0.5", "-p", "seed:=4"]


def test_node_process_rejects_negative_inertia(ros_env):
    r = run_node("load.jd_kgm2:=-1e-4", env=ros_env)
    assert r.returncode == 2 and "load.jd_kgm2" in r.stderr and "> 0" in r.stderr


def test_node_fast_mode_stops_at_end(ros_env):
    t0 = time.monotonic()
    r = run_node("realtime:=false", "profile:=training", "duration_s:=2", "on_end:=stop", env=ros_env)
    assert r.returncode == 0, r.stderr
    assert "sent 2000 samples" in r.stderr
    assert time.monotonic() - t0 < 15


def test_node_streams_samples_and_follows_speed_ref(ctx, ros_env):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from bldc_core import rosqos
    from bldc_core.estimator_node import make_executor

    node = rclpy.create_node("test_sim_node_client", context=ctx)
    got = []
    node.create_subscription(JointState, SAMPLES, got.append, rosqos.samples_qos())
    ref_pub = node.create_publisher(Float64, SPEED_REF, rosqos.qos("speed_ref"))
    ex = make_executor(ctx)
    ex.add_node(node)
    proc = subprocess.Popen([sys.executable, "-m", "bldc_sim_node.node", "--ros-args", "-p", "profile:=none",
                             "-p", "wait_for_subscribers:=1", "-p", "max_lag_s:=0"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def spin_until(cond, timeout):
            end = time.monotonic() + timeout
            while time.monotonic() < end and not cond():
                ex.spin_once(timeout_sec=0.05)
            return cond()

        assert spin_until(lambda: len(got) >= 1000, 15), f"only {len(got)} samples"
        assert spin_until(lambda: ref_pub.get_subscription_count() > 0, 5)
        n_before = len(got)
        ref_pub.publish(Float64(data=30.0))
        assert spin_until(lambda: len(got) >= n_before + 1500, 10)
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0]
        ex.shutdown()
        node.destroy_node()
    assert all(tuple(m.name) == SAMPLE_FIELDS and m.header.frame_id == "sim" for m in got)
    pos = np.array([m.position for m in got])
    assert pos.shape[1] == 6 and np.all(np.isfinite(pos)), "non-finite sample values"
    ns = np.array([msgconv.stamp_to_ns(m.header.stamp) for m in got])
    assert np.all(np.diff(ns) == 1_000_000), "stamps must advance exactly 1 ms (no gap, no repeat)"
    assert abs(ns[0] / 1e9 - time.time()) < 60, "real-time stamps are wall-clock time"
    omega = pos[:, SAMPLE_FIELDS.index("omega")]
    assert np.all(np.abs(omega[:n_before - 50]) < 0.5), "profile none: the motor rests until a speed_ref"
    assert abs(omega[-200:].mean() - 30.0) < 1.0, f"speed {omega[-200:].mean():.2f} rad/s, ref 30"
    assert np.ptp(pos[-500:, SAMPLE_FIELDS.index("theta_e")]) > 1.0, "the rotor angle turns"
    assert "speed_ref received" in out
