"""EKF baseline (ros2_ws/src/ekf_node): filter numerics on simulated runs, robustness, calibration,
the CLI bench, the node, and the real validation run against the authors' EKF."""

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from bldc_core.estimator import Sample, make_estimator, run_estimator
from bldc_core.metrics import score
from bldc_core.params import params_from_mapping
from bldc_core.recording import read_csv
from bldc_core.units import RAD_S_PER_RPM, RPM_PER_RAD_S

ekf_filter = pytest.importorskip("ekf.filter")
from ekf import calibrate  # noqa: E402
from bldc_core.estimator import Decimator  # noqa: E402
from ekf.filter import EKF, EKFConfig, load_config, make_default  # noqa: E402

#: documented in docs/ekf.md: from a wrong angle (off by pi) and a wrong speed the filter is back
#: within 10 % of the true speed in this time (measured on the simulated run below: see the test)
RECOVERY_BAR_S = 1.0

TRUE = {"motor.rs_ohm": 0.5, "motor.ls_h": 1.1e-3, "motor.psi_wb": 0.0135}  # a motor off nominal


@pytest.fixture(scope="module")
def sim():
    """8 s closed-loop run of a known motor (random steps 50-400 rpm), 100 Hz and 1 kHz logs."""
    from bldc_sim import Effects, simulate
    from bldc_sim.profiles import random_steps

    params = params_from_mapping(TRUE)
    ref = random_steps(1, np.random.default_rng(3), duration_s=8.0, hold_s=(1.0, 2.0), start_zero_s=0.3)
    res = simulate(params, ref, Effects(current_noise_a=0.005, voltage_noise_v=0.02), seed=1, log_1khz=True,
                   theta0_rad=1.0)
    return {"rec": res.recording(0), "rec1k": res.recording(0, rate="1khz"), "params": params}


def sim_config(**kw):
    """The shipped noise tuning with the simulated motor's true parameters."""
    return dataclasses.replace(load_config(), rs_ohm=TRUE["motor.rs_ohm"], ls_h=TRUE["motor.ls_h"],
                               psi_wb=TRUE["motor.psi_wb"], **kw)


def samples(rec, start=0, stop=None):
    cols = [np.asarray(rec[c], float)[start:stop] for c in ("t", "va", "vb", "ia", "ib")]
    return [Sample(*x) for x in zip(*(c.tolist() for c in cols))]


# --- model and numerics -------------------------------------------------------------------------------

@pytest.mark.parametrize("hold", ["foh", "zoh"])
def test_jacobians_match_finite_differences(hold):
    f = EKF(EKFConfig(rs_ohm=1.1, ls_h=2e-3, psi_wb=0.012, j_kgm2=9e-4, b_nms=1e-4, coulomb_nm=0.01,
                      input_hold=hold))
    x, v0, v1 = np.array([0.1, 0.3, 30.0, 1.0]), 1 + 2j, -1.5 + 2.5j
    _, F = f.predict_state(x, v0, v1)
    _, H = f.measure(x)
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-6
        df = f.predict_state(x + d, v0, v1)[0] - f.predict_state(x - d, v0, v1)[0]
        df[3] = (df[3] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(df / 2e-6, F[:, j], atol=1e-6)
        dh = np.subtract(f.measure(x + d)[0], f.measure(x - d)[0]) / 2e-6
        np.testing.assert_allclose(dh, H[:, j], atol=1e-6)


def test_exact_discretisation_matches_fine_integration():
    """One 10 ms step of the filter model = 10 000 tiny Euler steps of the continuous model."""
    cfg = EKFConfig(rs_ohm=0.4, ls_h=1.5e-3, psi_wb=0.013)
    f = EKF(cfg)
    x = np.array([0.2, -0.5, 35.0, 0.3])  # 35 rad/s: the rotor turns 2.45 rad electrical in the step
    v0, v1 = 2.0 - 1.0j, 1.0 + 2.5j
    xn, _ = f.predict_state(x, v0, v1)
    n, T, p = 50000, cfg.ts_s, cfg.pole_pairs
    i, we = complex(x[0], x[1]), p * x[2]
    vd0, vd1 = v0 * np.exp(-1j * x[3]), v1 * np.exp(-1j * (x[3] + we * T))
    for k in range(n):
        v = vd0 + (vd1 - vd0) * (k + 0.5) / n
        i += T / n * ((v - cfg.rs_ohm * i - 1j * we * cfg.psi_wb) / cfg.ls_h - 1j * we * i)
    assert abs(complex(xn[0], xn[1]) - i) < 1e-3
    assert xn[2] == x[2] and math.isclose(xn[3], (x[3] + we * T + np.pi) % (2 * np.pi) - np.pi)


def test_converges_on_simulated_run(sim):
    rec = sim["rec"]
    est = run_estimator(EKF(sim_config()), rec)
    after = slice(100, None)  # after the first second
    err = est[after] - sim["rec"]["omega"][after]
    assert np.sqrt(np.mean(err ** 2)) < 15.0, np.sqrt(np.mean(err ** 2))


def test_joseph_form_keeps_covariance_symmetric_positive_definite(sim):
    for cfg in (sim_config(), sim_config(r_a2=1e-12, p0_omega_rad2_s2=1e6, p0_theta_rad2=10.0)):
        ekf = EKF(cfg)
        min_eig = np.inf
        for s in samples(sim["rec"], 0, 400):
            ekf.step(s)
            assert np.array_equal(ekf.P, ekf.P.T)
            min_eig = min(min_eig, np.linalg.eigvalsh(ekf.P).min())
        assert min_eig > 0.0


def test_nan_and_inf_inputs_are_rejected_without_touching_the_state(sim):
    ekf = EKF(sim_config())
    ss = samples(sim["rec"], 0, 300)
    for s in ss[:200]:
        ekf.step(s)
    x, P = ekf.x.copy(), ekf.P.copy()
    for bad in (dataclasses.replace(ss[200], ia=math.nan), dataclasses.replace(ss[200], vb=math.inf),
                dataclasses.replace(ss[200], t_s=math.nan), ss[199]):  # the last: not later than the previous
        e = ekf.step(bad)
        assert not e.valid and math.isfinite(e.omega_rad_s) and math.isfinite(e.variance)
        assert np.array_equal(ekf.x, x) and np.array_equal(ekf.P, P)
    assert ekf.rejected == 4
    outs = [ekf.step(s) for s in ss[200:]]
    assert all(o.valid and math.isfinite(o.omega_rad_s) for o in outs) and ekf.resets == 0


def test_gap_in_samples_is_predicted_through(sim):
    rec, ss = sim["rec"], samples(sim["rec"])
    ekf = EKF(sim_config())
    est = []
    for k, s in enumerate(ss):
        if 400 <= k < 403:  # three samples lost
            continue
        est.append((k, ekf.step(s).omega_rad_s * RPM_PER_RAD_S))
    err = [abs(w - rec["omega"][k]) for k, w in est if 403 <= k < 420]
    assert max(err) < 30.0 and ekf.resets == 0


def test_divergence_recovery_from_wrong_angle_and_speed(sim):
    """Restart mid-run with the angle off by pi and the speed far off; measure the recovery time."""
    rec = sim["rec"]
    w = np.asarray(rec["omega"], float)
    k0 = int(np.argmax(w[150:] > 250)) + 150  # a spinning motor
    ss = samples(rec, k0)
    for wrong_rpm in (-w[k0], 0.3 * w[k0], 2.0 * w[k0]):
        ekf = EKF(sim_config())
        ekf.reset(omega_rad_s=wrong_rpm * RAD_S_PER_RPM, theta_rad=rec["theta_e"][k0] + np.pi)
        est = np.array([ekf.step(s).omega_rad_s * RPM_PER_RAD_S for s in ss])
        ok = np.abs(est - w[k0:]) < 0.1 * np.maximum(np.abs(w[k0:]), 100.0)
        # recovered: within 10 % from then on for at least 0.5 s
        rec_k = next((k for k in range(len(ok) - 50) if ok[k:k + 50].all()), None)
        assert rec_k is not None and rec_k * 0.01 <= RECOVERY_BAR_S, (wrong_rpm, rec_k, ekf.resets)


def test_lock_monitor_resets_a_filter_stuck_at_the_wrong_speed(sim):
    """With the pull-in disabled (no process noise on the speed) the EKF cannot leave a wrong speed by
    itself; the back-EMF lock monitor must detect it, reset and re-acquire."""
    rec = sim["rec"]
    w = np.asarray(rec["omega"], float)
    k0 = int(np.argmax(w[150:] > 250)) + 150
    ekf = EKF(sim_config(q_omega_rad2_s2=0.0, p0_omega_rad2_s2=1e-6))
    ekf.reset(omega_rad_s=0.0, theta_rad=0.0)
    est = np.array([ekf.step(s).omega_rad_s * RPM_PER_RAD_S for s in samples(rec, k0, k0 + 100)])
    assert ekf.resets >= 1 and "lost lock" in ekf.last_reset_reason
    assert np.abs(est[-20:] - w[k0 + 80:k0 + 100]).max() < 0.15 * w[k0]


def test_start_on_a_spinning_motor_acquires_from_back_emf(sim):
    rec = sim["rec"]
    w = np.asarray(rec["omega"], float)
    k0 = int(np.argmax(w[150:] > 250)) + 150
    est = np.array([e.omega_rad_s for e in map(EKF(sim_config()).step, samples(rec, k0, k0 + 30))])
    assert np.abs(est[2:] * RPM_PER_RAD_S - w[k0 + 2:k0 + 30]).max() < 0.2 * w[k0]


# --- calibration ------------------------------------------------------------------------------------

def test_calibration_recovers_known_motor_parameters(sim):
    res = calibrate.identify_motor([sim["rec"]])
    p = res["params"]
    assert p["rs_ohm"] == pytest.approx(TRUE["motor.rs_ohm"], rel=0.05)
    assert p["psi_wb"] == pytest.approx(TRUE["motor.psi_wb"], rel=0.02)
    assert p["ls_h"] == pytest.approx(TRUE["motor.ls_h"], rel=0.15)
    assert p["j_kgm2"] == pytest.approx(sim["params"].j_total_kgm2, rel=0.10)
    # the voltage replay of the identified model reproduces the recorded currents
    rep = calibrate.replay_currents(sim["rec"], p["rs_ohm"], p["ls_h"], p["psi_wb"])
    assert rep["current_rms_error_a"] < 0.15


def test_tune_never_returns_worse_than_its_start(validation_file):
    rec = read_csv(validation_file).slice(0, 600)
    base = load_config()
    start = calibrate.tuning_objective(dataclasses.replace(base, r_a2=calibrate.FIXED_R_A2), rec,
                                       restarts=(200,))["objective"]
    res = calibrate.tune(base, rec, n_trials=3, seed=1, restarts=(200,))
    assert res["n_trials"] == 3 and res["best"]["objective"] <= start + 1e-9


def test_tuning_refuses_test_files(real_files):
    from ekf.cli import _guard_validation

    test_file = next(f for f in real_files if not f.name.startswith("inertia13"))
    with pytest.raises(ValueError, match="validation"):
        _guard_validation([test_file], allow=False)


# --- config, registry, decimation -------------------------------------------------------------------

def test_shipped_config_loads_and_bad_options_are_named(tmp_path):
    cfg = load_config()
    assert cfg.psi_wb < 0.9 * EKFConfig().psi_wb  # the calibrated flux, not the nominal one
    assert make_estimator("ekf").name == "ekf"
    with pytest.raises(ValueError, match="rs_ohmm"):
        make_default(rs_ohmm=1.0)
    with pytest.raises(ValueError, match="ls_h"):
        make_default(ls_h=-1.0)
    p = ekf_filter.save_config(cfg, tmp_path / "c.json", meta={"x": 1})
    assert load_config(p) == cfg and json.loads(p.read_text())["meta"] == {"x": 1}


def test_decimator_takes_every_tenth_sample_and_relocks():
    d = Decimator(0.01)
    t = np.arange(0, 0.1, 0.001)
    assert [k for k, tk in enumerate(t) if d.accept(float(tk))] == list(range(0, 100, 10))
    d.reset()
    kept = [tk for tk in (0.0, 0.001, 0.011, 0.0115, 0.05, 0.051, 0.06) if d.accept(tk)]
    assert kept == [0.0, 0.011, 0.05, 0.06]


# --- real data, bench --------------------------------------------------------------------------------

def test_real_validation_file_beats_the_authors_ekf(validation_file):
    rec = read_csv(validation_file)
    ekf = make_default()
    est = run_estimator(ekf, rec)
    ours = score(est, rec["omega"])["rmse_rpm"]
    theirs = score(rec["omega_ekf"], rec["omega"])["rmse_rpm"]
    assert ours < theirs, (ours, theirs)
    assert ekf.resets == 0


def test_bench_prints_json(tmp_path, real_files, capsys):
    from bldc_core.cli import main

    out = tmp_path / "bench.json"
    rc = main(["bench", "ekf", "--json", str(out), "--repeats", "1", "--real-dir", str(real_files[0].parent)])
    doc = json.loads(out.read_text())
    assert set(doc["rmse_rpm"]) == {f.stem for f in real_files}
    assert doc["median_step_us"] > 0 and doc["p99_step_us"] >= doc["median_step_us"]
    assert doc["rmse_pass"] and rc in (0, 1)  # timing on a loaded CI machine is reported, not asserted here


# --- node --------------------------------------------------------------------------------------------

def test_node_decimates_and_publishes_finite_estimates(sim, monkeypatch):
    rclpy = pytest.importorskip("rclpy")
    import os

    from geometry_msgs.msg import TwistWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from bldc_core import msgconv, rosqos, topics
    from bldc_core.estimator_node import EstimatorNode
    from ekf_node.node import OPTIONS, _make

    monkeypatch.setenv("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = EstimatorNode("ekf_node", _make, OPTIONS, context=ctx, parameter_overrides=[
            Parameter("ekf.rs_ohm", value=TRUE["motor.rs_ohm"]),
            Parameter("ekf.ls_h", value=TRUE["motor.ls_h"]),
            Parameter("ekf.psi_wb", value=TRUE["motor.psi_wb"])])
        peer = rclpy.create_node("ekf_test_peer", context=ctx)
        got = []
        peer.create_subscription(TwistWithCovarianceStamped, topics.estimate_topic("ekf"), got.append,
                                 rosqos.qos("estimate"))
        pub = peer.create_publisher(JointState, topics.SAMPLES,
                                    rosqos.qos("samples"))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(peer)
        r1 = sim["rec1k"]
        n = 2000
        for _ in range(50):  # discovery
            ex.spin_once(timeout_sec=0.02)
            if pub.get_subscription_count():
                break
        for k in range(n):
            s = Sample(float(r1["t"][k]), float(r1["va"][k]), float(r1["vb"][k]), float(r1["ia"][k]), float(r1["ib"][k]))
            if k in (1000, 1500):  # a NaN sample on a decimation slot: skipped, the next one is taken
                s = dataclasses.replace(s, ia=math.nan)
            pub.publish(msgconv.sample_to_msg(s))
            ex.spin_once(timeout_sec=0.0)  # one callback per call: keep up with the stream
            ex.spin_once(timeout_sec=0.0)
        deadline = time.monotonic() + 10.0
        while (node.count < n or len(got) < n // 10) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
        assert node.count == n, (node.count, len(got))
        assert node.bad_messages == 2
        assert len(got) == n // 10
        assert all(m.header.frame_id == "ekf" and math.isfinite(m.twist.twist.angular.z)
                   and m.twist.covariance[35] > 0 for m in got)
        # identical to the offline filter on every 10th sample, up to the first NaN
        offline = EKF(sim_config())
        ref = [offline.step(s).omega_rad_s for s in samples(r1, 0, 1000)[::10]]
        np.testing.assert_allclose([m.twist.twist.angular.z for m in got[:100]], ref, rtol=0, atol=1e-9)
        ex.shutdown()
        node.destroy_node()
        peer.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
